"""llampc: Look-Back and Look-Ahead Adaptive MPC (LLA-MPC) for autonomous racing."""

__version__ = "0.1.0"
