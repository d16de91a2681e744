"""The bench's figures (minimotovla/bench.py) agree with each other and with the models they describe."""
import pytest

from minimotovla.bench import format_table, run_bench


@pytest.fixture(scope="module")
def bench():
    return run_bench("tiny", threads=1, repeats=3, batch=2)


def test_parameter_counts_are_the_models_own_and_their_parts_add_up(bench):
    from minimotovla.model import MotoVLA, model_config
    from minimotovla.train.stage0_data import build_tokenizer

    tok = build_tokenizer()
    for name in ("tiny", "classroom"):
        p, model = bench["parameters"][name], MotoVLA(model_config(name, len(tok)))
        assert p["total"] == sum(t.numel() for t in model.parameters())
        assert p["vlm_total"] == sum(t.numel() for t in model.vlm.parameters())
        assert p["vision_encoder"] + p["vlm_decoder"] == p["vlm_total"]
        assert p["vlm_total"] + p["predictor_transformer"] + p["predictor_io"] == p["total"]
    paper = bench["parameters"]["paper"]
    assert 250e6 < paper["predictor_transformer"] < 350e6          # about 300M, built on the meta device
    assert paper["vlm_total"] + paper["predictor_transformer"] + paper["predictor_io"] == paper["total"]


def test_sampling_with_the_kv_cache_is_faster_and_the_ratio_is_of_the_two(bench):
    s = bench["sampling"]
    assert s["cached_min_ms"] < s["uncached_min_ms"]                # the prefix once instead of at every step
    assert s["ratio"] == pytest.approx(s["cached_ms"] / s["uncached_ms"], rel=1e-12) and s["ratio"] < 1
    assert s["cached_min_ms"] <= s["cached_ms"] <= s["cached_p90_ms"]


def test_throughput_step_time_and_flop_rate_agree(bench):
    peak = bench["matmul_gflops"] * 1e9
    for stage in ("stage0", "stage1", "stage2"):
        t = bench["training"][stage]
        assert t["samples_per_s"] * t["step_ms"] / 1e3 == pytest.approx(t["batch"]) and t["batch"] == 2
        rate = t["gflop_per_step"] * 1e9 / (t["step_ms"] / 1e3)
        assert t["fraction_of_matmul_peak"] == pytest.approx(rate / peak) and 0 < t["fraction_of_matmul_peak"] < 1
    for r in bench["rollouts"].values():
        assert r["steps_per_s"] >= r["episodes_per_s"] > 0                # every episode takes one step at least


def test_the_table_shows_the_figures(bench):
    table = format_table(bench)
    s = bench["sampling"]
    assert f"{s['cached_ms']:8.2f} ms" in table and f"{s['ratio']:8.3f}" in table
    assert f"{bench['parameters']['paper']['total']:>16,}" in table


def predictor_matmul_flops(cfg, state_dim: int, elem_dim: int) -> tuple[int, int]:
    """(FLOPs of one sample's Predictor matmuls forward, FLOPs of its first encoders), counted by hand from the
    config: the 1 + c suffix tokens through every layer's QKV, output and gated MLP projections, and the IO set's
    encoders and decoder (model/predictor.py, model/attention.py)."""
    p, T = cfg.predictor, 1 + cfg.predictor.chunk
    D, H, Hkv, hd, M = p.width, p.n_heads, p.n_kv_heads, p.head_dim, p.mlp_dim
    layer = 2 * T * D * (H + 2 * Hkv) * hd + 2 * T * H * hd * D + 2 * T * (D * 2 * M + M * D)
    first = 2 * state_dim * D + 2 * p.chunk * elem_dim * D                 # state_in, chunk_in
    io = first + 2 * p.chunk * (2 * D * D + D * D + D * elem_dim)          # time MLP, decoder
    return p.depth * layer + io, first


def cached_attention_flops(cfg, prefix: int) -> int:
    """FLOPs of one sample's attention matmuls over a cached prefix of ``prefix`` tokens, forward and backward
    (``attention.cached_attention``): scores and weighted values over prefix + own keys forward; backward the
    queries' and the weights' gradients over all keys, the own keys' and values' gradients (the cached ones
    are frozen: none)."""
    p, T = cfg.predictor, 1 + cfg.predictor.chunk
    H, hd, keys = p.n_heads, p.head_dim, prefix + 1 + cfg.predictor.chunk
    fwd = 2 * (2 * H * T * keys * hd)
    bwd = 2 * (2 * H * T * keys * hd) + 2 * (2 * H * T * T * hd)
    return p.depth * (fwd + bwd)


def test_the_experiment_path_figures_agree_with_a_flop_count_by_hand(bench):
    from minimotovla.train.speed import stage2_model
    from minimotovla.train.stage0_data import build_tokenizer

    e, peak = bench["experiment"], bench["matmul_gflops"] * 1e9
    for name in ("stage2_cached", "stage1_cached"):
        t = e[name]
        assert t["samples_per_s"] * t["step_ms"] / 1e3 == pytest.approx(t["batch"])
        rate = t["mflop_per_sample"] * 1e6 * t["samples_per_s"]
        assert t["fraction_of_matmul_peak"] == pytest.approx(rate / peak)
    model = stage2_model("tiny", len(build_tokenizer()))
    fwd, first = predictor_matmul_flops(model.cfg, model.cfg.predictor.proprio_dim, 7)
    # backward: a weight gradient and an input gradient per matmul, except the inputs of the first encoders
    # (data, no gradient); the attention over the cached prefix as counted by cached_attention_flops
    assert e["stage2_cached"]["mflop_per_sample"] * 1e6 == 3 * fwd - first + cached_attention_flops(
        model.cfg, e["prefix_tokens"])
    assert e["cache_build"]["samples_per_s"] > 0
