"""Fixtures of the robustness tests: the CLI in-process, and fast race settings."""

import pytest

from llampc.cli.main import main


@pytest.fixture
def cli(capsys):
    """``cli(*argv) -> (rc, stdout, stderr)``: ``llampc.cli.main.main`` with the output captured."""

    def run(*argv):
        rc = main([str(a) for a in argv])
        out, err = capsys.readouterr()
        return rc, out, err

    return run


@pytest.fixture
def cli_error(cli):
    """``cli_error(*argv) -> message``: asserts exit code 2 and exactly one stderr line
    ``llampc: error: ...`` without a traceback, and returns that line."""

    def run(*argv):
        rc, out, err = cli(*argv)
        lines = err.strip().splitlines()
        assert rc == 2, (rc, out, err)
        assert len(lines) == 1, err
        assert lines[0].startswith("llampc: error: "), err
        assert "Traceback" not in err and "Traceback" not in out
        return lines[0]

    return run
