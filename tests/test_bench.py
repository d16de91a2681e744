"""The bench runs and reports every figure the model issue asks for (no timing asserted)."""
from minimotovla.bench import format_table, run_bench


def test_bench_reports_every_figure():
    r = run_bench("tiny", threads=1, repeats=2, batch=2)
    assert r["parameters"]["paper"]["predictor_transformer"] > 250e6  # about 300M, built on the meta device
    s = r["sampling"]
    assert s["cached_ms"] > 0 and s["uncached_ms"] > 0 and abs(s["ratio"] - s["cached_ms"] / s["uncached_ms"]) < 1e-9
    for stage in ("stage0", "stage1", "stage2"):
        t = r["training"][stage]
        assert t["samples_per_s"] > 0 and 0 < t["fraction_of_matmul_peak"] < 1
    assert "with KV cache" in format_table(r)
