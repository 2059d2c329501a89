from llampc.experiments.provenance import fingerprint, isa_level


def test_isa_level_follows_the_kernel_clones():
    v3 = ["sse2", "avx", "avx2", "fma", "bmi2"]
    assert isa_level(v3) == "x86-64-v3"
    assert isa_level(v3 + ["avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"]) == "x86-64-v4"
    assert isa_level(v3 + ["avx512f"]) == "x86-64-v3"  # AVX-512 foundation alone is not v4
    assert isa_level(["sse2"]) == "baseline"


def test_fingerprint_is_plain_data_and_stable():
    a, b = fingerprint(), fingerprint()
    assert a == b and a["python"].count(".") == 2
    assert all(isinstance(v, (str, type(None))) for v in a["packages"].values())
