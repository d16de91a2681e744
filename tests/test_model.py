"""The VLM + Predictor: cache equivalence, attention mask, io sets, freezing, errors."""
import pytest
import torch

from minimotovla.model import (
    IO_KINDS,
    ModelConfig,
    MotoVLA,
    PredictorConfig,
    attention_mask,
    io_shapes,
    model_config,
    parameter_table,
    predictor_ar,
)

torch.set_num_threads(1)  # tiny models: threads only add contention on a shared CPU
VOCAB = 40
TOL = 1e-5  # cached vs uncached: float32 rounding of the same computation
OVERFIT_STEPS = 200


def _model(io=IO_KINDS, seed=0):
    torch.manual_seed(seed)
    return MotoVLA(model_config("tiny", VOCAB), io=io).eval()


def _inputs(m, kind="points", B=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    T = 6
    tokens = torch.randint(5, VOCAB, (B, T), generator=g)
    valid = torch.ones(B, T, dtype=torch.bool)
    valid[B // 2, 4:] = B == 1                             # (B > 1) a shorter, right-padded prompt
    image = torch.rand(B, 3, 40, 48, generator=g)          # resized inside to the ViT's input
    s_shape, e_shape = io_shapes(kind, m.cfg.predictor)
    state = torch.randn(B, *s_shape, generator=g)
    x_tau = torch.randn(B, m.cfg.predictor.chunk, *e_shape, generator=g)
    tau = torch.rand(B, generator=g)
    return image, tokens, valid, state, x_tau, tau


@pytest.mark.parametrize("kind", IO_KINDS)
def test_cached_and_uncached_velocity_and_chunk_agree(kind):
    m = _model()
    image, tokens, valid, state, x_tau, tau = _inputs(m, kind)
    with torch.no_grad():
        v_joint = m.velocity_joint(image, tokens, valid, state, x_tau, tau, io=kind)
        v_cached = m.velocity(m.encode_prefix(image, tokens, valid), state, x_tau, tau, io=kind)
    assert v_joint.shape == x_tau.shape
    torch.testing.assert_close(v_cached, v_joint, atol=TOL, rtol=TOL)
    noise = torch.randn_like(x_tau)
    a = m.sample(image, tokens, valid, state, io=kind, noise=noise, use_cache=True)
    b = m.sample(image, tokens, valid, state, io=kind, noise=noise, use_cache=False)
    torch.testing.assert_close(a, b, atol=TOL, rtol=TOL)
    assert not torch.allclose(a, noise)                    # the sampler moved


def _mlp_head_model(seed=0):
    from dataclasses import replace

    cfg = model_config("tiny", VOCAB)
    torch.manual_seed(seed)
    return MotoVLA(replace(cfg, predictor=replace(cfg.predictor, action_head="mlp", head_width=32)),
                   io=("actions",)).eval()


def test_mlp_action_head_keeps_cache_equivalence_and_reads_the_state_directly():
    m = _mlp_head_model()
    image, tokens, valid, state, x_tau, tau = _inputs(m, "actions")
    with torch.no_grad():
        v_joint = m.velocity_joint(image, tokens, valid, state, x_tau, tau, io="actions")
        h = m.encode_prefix(image, tokens, valid)
        v_cached = m.velocity(h, state, x_tau, tau, io="actions")
        hp, io_set = m.hidden_cached(h, state, x_tau, tau, "actions")
        linear_only = io_set.out(hp[:, 1:])                              # (B, c, 7): the pi0 part of the decoder
        # the transformer's hidden of this state, the decoder handed another state: only the head can notice
        other = io_set.decode(hp[:, 1:], x_tau, state + 1, tau)
    torch.testing.assert_close(v_cached, v_joint, atol=TOL, rtol=TOL)
    assert not torch.allclose(v_cached, linear_only, atol=1e-4)          # the head adds something
    assert not torch.allclose(other, v_cached, atol=1e-4)                # and reads the state it is handed
    plain = _model(io=("actions",)).predictor.io["actions"]
    assert plain.head is None                                            # the default stays pi0's linear decoder
    assert torch.equal(plain.decode(hp[:, 1:, :plain.cfg.width], x_tau, state, tau),
                       plain.decode(hp[:, 1:, :plain.cfg.width], x_tau, state + 1, tau))


def test_unknown_action_head_is_a_clear_error():
    from dataclasses import replace

    cfg = model_config("tiny", VOCAB)
    with pytest.raises(ValueError, match="action_head must be one of"):
        MotoVLA(replace(cfg, predictor=replace(cfg.predictor, action_head="deep")), io=("actions",))


def test_state_token_does_not_see_the_noise():
    m = _model()
    image, tokens, valid, state, x_tau, tau = _inputs(m)
    with torch.no_grad():
        _, h1, _ = m.hidden_joint(image, tokens, valid, state, x_tau, tau, io="points")
        _, h2, _ = m.hidden_joint(image, tokens, valid, state, x_tau + 3.0, tau * 0.5, io="points")
        c1, _ = m.hidden_cached(m.encode_prefix(image, tokens, valid), state, x_tau + 3.0, tau, io="points")
    torch.testing.assert_close(h2[:, 0], h1[:, 0], atol=1e-6, rtol=0)      # state token unchanged
    torch.testing.assert_close(c1[:, 0], h1[:, 0], atol=TOL, rtol=TOL)
    assert (h2[:, 1:] - h1[:, 1:]).abs().max() > 1e-3     # ... while the noise tokens did change


def test_vlm_does_not_see_the_predictor():
    m = _model()
    image, tokens, valid, state, x_tau, tau = _inputs(m)
    with torch.no_grad():
        v1, p1, _ = m.hidden_joint(image, tokens, valid, state, x_tau, tau, io="points")
        v2, p2, _ = m.hidden_joint(image, tokens, valid, state * 5, torch.randn_like(x_tau), tau, io="points")
    torch.testing.assert_close(v2, v1, atol=1e-6, rtol=0)
    assert (p2 - p1).abs().max() > 1e-3


def test_noise_tokens_see_the_state_and_the_prefix():
    m = _model()
    image, tokens, valid, state, x_tau, tau = _inputs(m)
    with torch.no_grad():
        _, p1, _ = m.hidden_joint(image, tokens, valid, state, x_tau, tau, io="points")
        _, p2, _ = m.hidden_joint(image, tokens, valid, state + 1, x_tau, tau, io="points")
        _, p3, _ = m.hidden_joint(image.flip(-1), tokens, valid, state, x_tau, tau, io="points")
    assert (p2[:, 1:] - p1[:, 1:]).abs().max() > 1e-3
    assert (p3[:, 1:] - p1[:, 1:]).abs().max() > 1e-3


def test_mask_matches_the_table_in_docs_method():
    # 2 image, 2 prompt tokens (second one padding), then state and c = 2 noise tokens
    ar = torch.tensor([[0, 0, 0, 1]])
    ar = torch.cat([ar, predictor_ar(2, 1)], 1)
    valid = torch.tensor([[1, 1, 1, 0, 1, 1, 1]], dtype=torch.bool)
    expected = torch.tensor([
        # keys: img img txt pad state n1 n2
        [1, 1, 1, 0, 0, 0, 0],      # image
        [1, 1, 1, 0, 0, 0, 0],      # image
        [1, 1, 1, 0, 0, 0, 0],      # prompt
        [1, 1, 1, 1, 0, 0, 0],      # padding query (sees the prefix and itself; never read)
        [1, 1, 1, 0, 1, 0, 0],      # state: not the noise
        [1, 1, 1, 0, 1, 1, 1],      # noise: everything valid
        [1, 1, 1, 0, 1, 1, 1],
    ], dtype=torch.bool)
    assert torch.equal(attention_mask(ar, valid)[0], expected)
    assert torch.equal(expected, _mask_by_the_rule(ar[0], valid[0]))


def _mask_by_the_rule(ar, valid):
    """The rule of docs/method.md, one pair at a time: query i sees key j iff g_j <= g_i and j is
    valid (g = cumsum(ar)); every query sees itself (so a padding row is never empty)."""
    g, n = torch.cumsum(ar, 0), len(ar)
    return torch.tensor([[bool((g[j] <= g[i] and valid[j]) or i == j) for j in range(n)] for i in range(n)])


def test_mask_follows_the_rule_on_random_layouts():
    g = torch.Generator().manual_seed(0)
    for _ in range(20):
        n_vlm, n_pad, c = (int(v) for v in torch.randint(1, 6, (3,), generator=g))
        ar = torch.cat([torch.zeros(1, n_vlm + n_pad, dtype=torch.long), predictor_ar(c, 1)], 1)
        valid = torch.cat([torch.rand(1, n_vlm, generator=g) < 0.8, torch.zeros(1, n_pad, dtype=torch.bool),
                           torch.ones(1, 1 + c, dtype=torch.bool)], 1)
        valid[0, 0] = True
        assert torch.equal(attention_mask(ar, valid)[0], _mask_by_the_rule(ar[0], valid[0])), (n_vlm, n_pad, c)


def test_padding_does_not_change_the_prediction():
    m = _model()
    image, tokens, valid, state, x_tau, tau = _inputs(m, B=1)
    padded = torch.cat([tokens, torch.zeros(1, 3, dtype=torch.long)], 1)
    pvalid = torch.cat([valid, torch.zeros(1, 3, dtype=torch.bool)], 1)
    with torch.no_grad():
        a = m.velocity_joint(image, tokens, valid, state, x_tau, tau, io="points")
        b = m.velocity_joint(image, padded, pvalid, state, x_tau, tau, io="points")
    torch.testing.assert_close(a, b, atol=TOL, rtol=TOL)


def test_prefix_lm_stage0_answer_is_causal_prompt_bidirectional():
    m = _model()
    image, tokens, valid, *_ = _inputs(m, B=1)
    ar = torch.tensor([[0, 0, 0, 1, 1, 1]])
    with torch.no_grad():
        base = m.vlm(image, tokens, ar)
        later, prompt = tokens.clone(), tokens.clone()
        later[0, 5] = (later[0, 5] + 1) % VOCAB       # last answer token
        prompt[0, 2] = (prompt[0, 2] + 1) % VOCAB     # last prompt token
        l1, l2 = m.vlm(image, later, ar), m.vlm(image, prompt, ar)
    torch.testing.assert_close(l1[0, :5], base[0, :5], atol=1e-6, rtol=0)    # the past ignores the future
    assert (l2[0, 0] - base[0, 0]).abs().max() > 1e-4     # the first prompt token sees the last one


def test_swapping_io_sets_keeps_the_transformer_bit_identical():
    m = _model(io=("points",))
    before = {k: v.clone() for k, v in m.state_dict().items() if not k.startswith("predictor.io.")}
    old_io = {k: v.clone() for k, v in m.predictor.io["points"].state_dict().items()}
    m.predictor.remove_io("points")
    fresh = m.predictor.add_io("actions")
    after = {k: v for k, v in m.state_dict().items() if not k.startswith("predictor.io.")}
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert list(m.predictor.io) == ["actions"] and fresh.kind == "actions"
    m.predictor.add_io("points")                           # fresh, not the old weights
    assert not torch.equal(m.predictor.io["points"].state_in.weight, old_io["state_in.weight"])
    image, tokens, valid, state, x_tau, tau = _inputs(m, "actions")
    assert m.velocity_joint(image, tokens, valid, state, x_tau, tau, io="actions").shape == x_tau.shape


def test_freeze_vision_keeps_its_weights_while_the_rest_move():
    m = _model(io=("points",)).train()
    m.vlm.freeze_vision(True)
    before = {k: v.clone() for k, v in m.named_parameters()}
    opt = torch.optim.AdamW([p for p in m.parameters() if p.requires_grad], lr=1e-2)
    image, tokens, valid, state, x_tau, tau = _inputs(m)
    # the velocity reaches the VLM only through its keys/values; the LM term reaches the rest of it
    loss = m.velocity_joint(image, tokens, valid, state, x_tau, tau).pow(2).mean() \
        + m.vlm(image, tokens, valid=valid).pow(2).mean()
    loss.backward()
    opt.step()
    moved = {k: not torch.equal(before[k], p) for k, p in m.named_parameters()}
    assert not any(v for k, v in moved.items() if k.startswith("vlm.vision.")), "vision encoder moved"
    rest = [k for k in moved if not k.startswith("vlm.vision.")]
    assert all(moved[k] for k in rest), [k for k in rest if not moved[k]]
    m.vlm.freeze_vision(False)
    assert all(p.requires_grad for p in m.vlm.vision.parameters())


@pytest.mark.parametrize("kind, state_shape, elem_shape", [
    ("points", (16, 6), (16, 3)), ("actions", (7,), (7,)), ("tracks2d", (16, 4), (16, 2))])
def test_shapes_of_each_io_set(kind, state_shape, elem_shape):
    m = _model()
    assert io_shapes(kind, m.cfg.predictor) == (state_shape, elem_shape)
    image, tokens, valid, state, x_tau, tau = _inputs(m, kind, B=2)
    assert m.velocity_joint(image, tokens, valid, state, x_tau, tau, io=kind).shape == (2, 4, *elem_shape)
    assert m.sample(image, tokens, valid, state, io=kind).shape == (2, 4, *elem_shape)


def test_state_of_the_wrong_width_is_a_clear_error():
    m = _model()
    image, tokens, valid, state, x_tau, tau = _inputs(m, "points")
    with pytest.raises(ValueError, match="state for io set 'points' must be"):
        m.velocity_joint(image, tokens, valid, state[:, :10], x_tau, tau, io="points")
    a_img, a_tok, a_val, a_state, a_x, a_tau = _inputs(m, "actions")
    with pytest.raises(ValueError, match="state for io set 'actions'"):
        m.velocity(m.encode_prefix(a_img, a_tok, a_val), a_state[:, :6], a_x, a_tau, io="actions")


def test_chunk_length_differing_from_the_config_is_a_clear_error():
    m = _model()
    image, tokens, valid, state, x_tau, tau = _inputs(m, "actions")
    with pytest.raises(ValueError, match="c=4"):
        m.velocity_joint(image, tokens, valid, state, x_tau[:, :3], tau, io="actions")
    with pytest.raises(ValueError, match="c=4"):
        m.sample(image, tokens, valid, state, io="actions", noise=torch.randn(3, 5, 7))


def test_mismatched_towers_fail_at_construction():
    cfg = model_config("tiny", VOCAB)
    for field, value in (("depth", 3), ("n_heads", 4), ("head_dim", 8), ("n_kv_heads", 2)):
        bad = ModelConfig(cfg.vlm, PredictorConfig(**{**cfg.predictor.__dict__, field: value}))
        with pytest.raises(ValueError, match=f"share {field}"):
            MotoVLA(bad)


def test_unknown_io_and_bad_image_are_clear_errors():
    m = _model()
    image, tokens, valid, state, x_tau, tau = _inputs(m)
    with pytest.raises(ValueError, match="several io sets"):
        m.velocity_joint(image, tokens, valid, state, x_tau, tau)
    with pytest.raises(ValueError, match="unknown io kind"):
        m.predictor.add_io("joints")
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        m.encode_prefix(image * 255, tokens, valid)
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        m.encode_prefix(image[:, :1], tokens, valid)


def test_config_round_trip_through_plain_dicts():
    cfg = model_config("classroom", 97)
    d = cfg.to_dict()
    assert ModelConfig.from_dict(d) == cfg
    assert all(isinstance(v, (int, float, str)) for v in d["predictor"].values())   # plain: weights_only-safe
    old = {**d, "predictor": {k: v for k, v in d["predictor"].items() if k not in ("action_head", "head_width")}}
    assert ModelConfig.from_dict(old) == cfg                 # a config saved before the action head existed


def test_paper_preset_counts_parameters_on_the_meta_device():
    t = parameter_table(model_config("paper"))
    assert 280e6 < t["predictor_transformer"] < 330e6            # the paper's ~300M predictor
    assert 2.8e9 < t["vlm_total"] < 3.0e9                        # PaliGemma 3B (SigLIP So400m + Gemma 2B)
    assert 380e6 < t["vision_encoder"] < 430e6
    assert model_config("paper").predictor.width == 1024 and model_config("paper").vlm.width == 2048


def test_packed_questions_see_the_image_and_themselves_only():
    from minimotovla.model.tokenizer import Tokenizer

    tok = Tokenizer.build(["detect red cube is there a cup yes no ; plate"], n_loc=8)
    torch.manual_seed(0)
    vlm = MotoVLA(model_config("tiny", len(tok))).vlm.eval()
    image = torch.rand(1, 3, 32, 32)
    rows = [[("detect red cube", "<loc0001><loc0002><loc0003><loc0004> red cube"), ("is there a cup", "no")]]
    other = [[("detect red cube", "<loc0001><loc0002><loc0003><loc0004> red cube"), ("is there a plate", "yes")]]
    with torch.no_grad():
        a = vlm(image, *_packed(tok, rows))
        b = vlm(image, *_packed(tok, other))
        alone = vlm(image, *_packed(tok, [rows[0][1:]]))                 # the second question by itself
    n1 = 5 + 7                                     # <bos> detect red cube <sep> + 4 locs, 2 words, <eos>
    torch.testing.assert_close(b[0, :n1], a[0, :n1], atol=1e-6, rtol=0)          # q1 does not see q2
    torch.testing.assert_close(a[0, n1:n1 + alone.shape[1]], alone[0], atol=1e-5, rtol=1e-5)  # positions restart
    assert (b[0, n1:] - a[0, n1:]).abs().max() > 1e-4


def _packed(tok, rows):
    tokens, ar, valid, _, segment, text_pos = tok.encode_packed(rows)
    return tokens, ar, valid, segment, text_pos


def test_both_stems_keep_the_token_grid():
    from minimotovla.model import VisionConfig, VisionEncoder

    for stem in ("patch", "resnet"):
        enc = VisionEncoder(VisionConfig(image_size=48, patch_size=12, width=32, depth=1, n_heads=2, mlp_dim=64,
                                         stem=stem))
        assert enc(torch.rand(2, 3, 48, 48)).shape == (2, 16, 32)
    with pytest.raises(ValueError, match="stem"):
        VisionEncoder(VisionConfig(image_size=48, patch_size=12, stem="fancy"))
    with pytest.raises(ValueError, match="stem"):                              # the unused conv stem is gone
        VisionEncoder(VisionConfig(image_size=48, patch_size=12, stem="conv"))


# ------------------------------------------------------------------ training on the masked flow-matching loss
def _masked_batch(m, seed=2):
    """One fixed points batch: inputs, data chunk x, noise eps, times tau and a mask losing some points."""
    image, tokens, valid, state, x, _ = _inputs(m, "points", B=2, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    eps, tau = torch.randn(x.shape, generator=g), torch.tensor([0.3, 0.7])
    mask = torch.ones(x.shape[:3], dtype=torch.bool)      # (B, c, n)
    mask[0, :, 10:] = False                               # sample 0 lost its last 6 points
    mask[1, 2:, :4] = False                               # sample 1 lost 4 points half-way through the chunk
    return (image, tokens, valid, state), x, eps, tau, mask


def _masked_loss(m, inputs, x, eps, tau, mask):
    from minimotovla.flow import flow_matching_loss

    image, tokens, valid, state = inputs
    velocity = lambda x_tau, t: m.velocity_joint(image, tokens, valid, state, x_tau, t, io="points")  # noqa: E731
    return flow_matching_loss(velocity, x, eps=eps, tau=tau, mask=mask)


def test_tiny_model_overfits_one_batch_with_the_masked_loss():
    m = _model(io=("points",)).train()
    batch = _masked_batch(m)
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3, weight_decay=0.0)
    losses = []
    for _ in range(OVERFIT_STEPS):
        loss = _masked_loss(m, *batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[0] > 1.0                               # ~ E|u|^2 = 2 per element at the start
    assert losses[-1] < losses[0] / 100, (losses[0], losses[-1])


def _loss_and_grads(m, batch):
    m.zero_grad()
    loss = _masked_loss(m, *batch)
    loss.backward()
    return loss.detach(), {k: p.grad.clone() for k, p in m.named_parameters() if p.grad is not None}


def _retarget(x, eps, tau, where, d=5.0):
    """Move the target u = x - (1 - s) eps by about d where ``where`` holds, leaving x_tau (the model's input) as it was."""
    from minimotovla.flow import SIGMA_MIN

    t = tau[:, None, None, None]
    shift = torch.where(where[..., None], torch.full_like(x, d), torch.zeros_like(x))
    return x + shift, eps - t * shift / (1 - (1 - SIGMA_MIN) * t)


def test_masked_out_targets_do_not_affect_the_loss_or_its_gradient():
    from minimotovla.flow import noisy_sample

    m = _model(io=("points",)).train()
    inputs, x, eps, tau, mask = _masked_batch(m)
    ref_loss, ref_grads = _loss_and_grads(m, (inputs, x, eps, tau, mask))
    x2, eps2 = _retarget(x, eps, tau, ~mask)
    torch.testing.assert_close(noisy_sample(x2, eps2, tau), noisy_sample(x, eps, tau), atol=1e-5, rtol=0)
    loss, grads = _loss_and_grads(m, (inputs, x2, eps2, tau, mask))
    torch.testing.assert_close(loss, ref_loss, atol=1e-5, rtol=1e-5)
    assert grads.keys() == ref_grads.keys()
    for k in ref_grads:
        torch.testing.assert_close(grads[k], ref_grads[k], atol=1e-5, rtol=1e-4, msg=k)
    x3, eps3 = _retarget(x, eps, tau, mask)               # the same change where the mask holds: it counts
    loss3, _ = _loss_and_grads(m, (inputs, x3, eps3, tau, mask))
    assert loss3 > ref_loss + 1.0


@pytest.mark.parametrize("n_kv", [1, 2])
def test_cached_attention_is_one_softmax_over_past_and_own_keys(n_kv):
    """The two-part attention over [past ; own] equals SDPA over the concatenated keys (values and gradients),
    for multi-query and grouped heads, with padding in the past and a block mask on the own tokens."""
    import torch.nn.functional as F

    from minimotovla.model.attention import additive_mask, cached_attention

    g = torch.Generator().manual_seed(0)
    B, H, Nq, L, hd = 3, 4, 5, 7, 8
    q = torch.randn(B, H, Nq, hd, generator=g, requires_grad=True)
    k, v = (torch.randn(B, n_kv, Nq, hd, generator=g, requires_grad=True) for _ in range(2))
    past = tuple(torch.randn(B, n_kv, L, hd, generator=g) for _ in range(2))
    mask = torch.rand(B, Nq, L + Nq, generator=g) > 0.3
    mask[..., L:] |= torch.eye(Nq, dtype=torch.bool)                           # every row sees itself
    want = F.scaled_dot_product_attention(q, torch.cat([past[0], k], 2), torch.cat([past[1], v], 2),
                                          attn_mask=mask[:, None], enable_gqa=n_kv != H)
    for m in (mask, additive_mask(mask)):
        got = cached_attention(q, k, v, past, m)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
        grads = torch.autograd.grad(got.square().sum(), (q, k, v))
        ref = torch.autograd.grad(want.square().sum(), (q, k, v), retain_graph=True)
        for a, b in zip(grads, ref):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
