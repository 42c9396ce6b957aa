"""The lean Llama-family forward (rlhf.fast_forward) computes what the Hugging Face forward computes.

Each check runs the same inputs through the model's own HF forward (``set_fast_forward("off")``) and through the
lean path, on tiny random Llama (grouped-query attention, tied head), Qwen2 (q/k/v bias, untied) and Mistral (no
window) models: logits at the real positions, token log-probs, gradients of every parameter, with right and
left padding and the shared-prompt 4-D mask; the sampler's tokens and log-probs with its pre-allocated cache.
LoRA (peft) models run the lean path with their LoRA layers called as modules: adapter on (with dropout),
off (the DPO/PPO reference) and merged give peft's numbers. Other architectures, other peft methods, gradient
checkpointing and ``off`` must fall back to HF's forward.
"""

from __future__ import annotations

import pytest
import torch

from rlhf import fast_forward as ff
from rlhf.rollout import sample
from rlhf.sequence import position_ids_from_mask, sequence_logprobs, shared_prompt_layout, shared_prompt_logprobs

TOL = dict(rtol=1e-4, atol=1e-5)
V = 97


def _model(arch: str, **over):
    import transformers

    common = dict(vocab_size=V, hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
                  num_key_value_heads=2, max_position_embeddings=64, pad_token_id=0, eos_token_id=1)
    cls = {"llama": transformers.LlamaConfig, "qwen2": transformers.Qwen2Config,
           "mistral": transformers.MistralConfig}[arch]
    extra = {"llama": dict(tie_word_embeddings=True), "qwen2": dict(tie_word_embeddings=False),
             "mistral": dict(sliding_window=None, tie_word_embeddings=False)}[arch]
    attn = over.pop("attn", "sdpa")
    torch.manual_seed(0)
    return transformers.AutoModelForCausalLM.from_config(cls(**(common | extra | over)), dtype=torch.float32,
                                                         attn_implementation=attn)


@pytest.fixture(autouse=True)
def _auto_mode():
    ff.set_fast_forward("auto")
    yield
    ff.set_fast_forward("auto")


def _batch(side: str, B: int = 4, T: int = 12):
    g = torch.Generator().manual_seed(1)
    ids = torch.randint(2, V, (B, T), generator=g)
    lengths = torch.tensor([T, T - 3, 5, T - 1])[:B]
    real = torch.arange(T)[None] < lengths[:, None]
    if side == "left":
        real = real.flip(-1)
    mask = real.long()
    ids = torch.where(real, ids, torch.zeros_like(ids))
    response = mask * (mask.cumsum(-1) > 2)  # every response has a real prompt of 2 tokens before it
    return ids, mask, response


def _both(model, fn):
    """``fn()`` and the gradients of every parameter, on HF's forward and on the lean one."""
    out = []
    for mode in ("off", "auto"):
        ff.set_fast_forward(mode)
        model.zero_grad(set_to_none=True)
        value = fn()
        value.sum().backward()
        out.append((value.detach(), [p.grad.clone() for p in model.parameters()]))
    return out


@pytest.mark.parametrize("arch", ["llama", "qwen2", "mistral"])
def test_plan_chosen_for_llama_family(arch):
    assert ff.lean_plan(_model(arch)) is not None


@pytest.mark.parametrize("arch", ["llama", "qwen2", "mistral"])
@pytest.mark.parametrize("side", ["right", "left"])
def test_logits_logprobs_and_gradients_equal_hf(arch, side):
    model = _model(arch).train()
    ids, mask, response = _batch(side)
    pos = position_ids_from_mask(mask)
    (hf_logits, _), (lean_logits, _) = _both(model, lambda: ff.causal_lm_logits(model, ids, mask, pos))
    real = mask.bool()
    torch.testing.assert_close(lean_logits[real], hf_logits[real], **TOL)
    (hf_lp, hf_g), (lean_lp, lean_g) = _both(model, lambda: sequence_logprobs(model, ids, mask, response)[0])
    torch.testing.assert_close(lean_lp, hf_lp, **TOL)
    for a, b in zip(lean_g, hf_g):
        torch.testing.assert_close(a, b, **TOL)


def _pair_batch(B: int = 3, P: int = 4, C: int = 5, R: int = 3) -> dict[str, torch.Tensor]:
    """A right-padded preference batch whose pairs share a P-token prompt (chosen C tokens, rejected R <= C)."""
    g = torch.Generator().manual_seed(2)
    prompt = torch.randint(2, V, (B, P), generator=g)
    chosen, rejected = torch.randint(2, V, (B, C), generator=g), torch.randint(2, V, (B, R), generator=g)
    c_ids, r_ids = torch.cat([prompt, chosen], 1), torch.cat([prompt, rejected, torch.zeros(B, C - R).long()], 1)
    r_mask = torch.cat([torch.ones(B, P + R), torch.zeros(B, C - R)], 1).long()
    batch = {"chosen_input_ids": c_ids, "rejected_input_ids": r_ids,
             "chosen_attention_mask": torch.ones_like(c_ids), "rejected_attention_mask": r_mask,
             "chosen_response_mask": torch.cat([torch.zeros(B, P), torch.ones(B, C)], 1).long(),
             "rejected_response_mask": torch.cat([torch.zeros(B, P), torch.ones(B, R), torch.zeros(B, C - R)], 1).long()}
    return batch


@pytest.mark.parametrize("arch", ["llama", "qwen2"])
def test_shared_prompt_mask_equal_hf(arch):
    model = _model(arch).train()
    batch = _pair_batch()
    layout = shared_prompt_layout(batch)
    assert layout is not None
    (hf, hf_g), (lean, lean_g) = _both(model, lambda: torch.stack(shared_prompt_logprobs(model, layout)))
    torch.testing.assert_close(lean, hf, **TOL)
    for a, b in zip(lean_g, hf_g):
        torch.testing.assert_close(a, b, **TOL)


@pytest.mark.parametrize("arch", ["llama", "qwen2", "mistral"])
@pytest.mark.parametrize("do_sample", [False, True])
def test_sampler_cache_gives_hf_tokens(arch, do_sample):
    model = _model(arch).eval()
    ids, mask, _ = _batch("left", B=4, T=7)
    ids, mask = ids.repeat(4, 1), mask.repeat(4, 1)
    # a quarter of the vocabulary stops a row, so rows end at different steps and the cache drops rows
    stop = list(range(1, V // 4)) if do_sample else [1]
    out = []
    for mode in ("off", "auto"):
        ff.set_fast_forward(mode)
        r = sample(model, ids, mask, max_new_tokens=10, eos_token_id=stop, pad_token_id=0, do_sample=do_sample,
                   generator=torch.Generator().manual_seed(3))
        out.append(r)
    hf, lean = out
    if do_sample:
        assert len(set(hf.lengths.tolist())) > 2
    assert torch.equal(lean.input_ids, hf.input_ids)
    torch.testing.assert_close(lean.logprobs, hf.logprobs, **TOL)


@pytest.mark.parametrize("arch", ["llama", "qwen2", "mistral"])
def test_cache_decode_step_equals_lean_hidden_bit_for_bit(arch, monkeypatch):
    """StaticCache.decode (a rollout's decode step with its weights looked up once) gives lean_hidden's numbers
    exactly: the same tokens and log-probs over whole rollouts (grouped-query attention with a tied head, q/k/v
    bias, compaction, keys past _SHORT_KEYS), and it is the path the steps took."""
    model = _model(arch).eval()
    with torch.no_grad():  # non-zero biases (HF initialises them to 0), so that a dropped bias shows
        for m in model.modules():
            if isinstance(m, torch.nn.Linear) and m.bias is not None:
                m.bias.normal_(0.0, 0.5)
    ids, mask, _ = _batch("left", B=4, T=7)
    ids, mask = ids.repeat(4, 1), mask.repeat(4, 1)
    taken = []
    decode = ff.StaticCache.decode

    def counted(self, *args):
        out = decode(self, *args)
        taken.append(out is not None)
        return out

    out = []
    for path in (counted, lambda self, *args: None):
        monkeypatch.setattr(ff.StaticCache, "decode", path)
        out.append([sample(model, ids, mask, max_new_tokens=10, eos_token_id=list(range(1, V // 4)), pad_token_id=0,
                           do_sample=True, generator=torch.Generator().manual_seed(seed)) for seed in range(3)])
    assert taken and all(taken)
    for fast, general in zip(*out):
        assert torch.equal(fast.input_ids, general.input_ids) and torch.equal(fast.logprobs, general.logprobs)
    assert len(set(out[0][0].lengths.tolist())) > 2  # rows ended apart: the cache dropped rows on the way


def test_cache_decode_step_falls_back():
    """StaticCache.decode declines (None: the caller runs lean_hidden) before the prefill and set_padding, with
    gradients on, under autocast, and for a LoRA model (no fused weights)."""
    import peft

    model = _model("llama").eval()
    plan = ff.lean_plan(model)
    ids, mask, _ = _batch("left", B=4, T=7)
    pos = position_ids_from_mask(mask)
    step_ids, step_pos = ids[:, :1], pos[:, -1:] + 1
    with torch.no_grad():
        cache = ff.StaticCache(plan, 12)
        assert cache.decode(step_ids, step_pos) is None  # no prefill yet
        ff.lean_hidden(plan, ids, pos, mask, cache)
        assert cache.decode(step_ids, step_pos) is None  # no padding mask yet
        cache.set_padding(torch.cat([mask, mask.new_ones(4, 5)], 1), torch.float32)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert cache.decode(step_ids, step_pos) is None
        assert cache.decode(step_ids, step_pos) is not None
    with torch.enable_grad():
        assert cache.decode(step_ids, step_pos + 1) is None
    cache.release()
    lora = peft.get_peft_model(_model("llama"), peft.LoraConfig(r=4, target_modules="all-linear")).eval()
    lplan = ff.lean_plan(lora)
    with torch.no_grad():
        cache = ff.StaticCache(lplan, 12)
        ff.lean_hidden(lplan, ids, pos, mask, cache)
        cache.set_padding(torch.cat([mask, mask.new_ones(4, 5)], 1), torch.float32)
        assert cache.decode(step_ids, step_pos) is None
    cache.release()


def test_static_cache_select_rows_keeps_the_rows():
    model = _model("llama").eval()
    plan = ff.lean_plan(model)
    ids, mask, _ = _batch("left", B=4, T=6)
    cache = ff.StaticCache(plan, 8)
    with torch.no_grad():
        ff.lean_hidden(plan, ids, position_ids_from_mask(mask), mask, cache)
    before = cache.keys[0][:, :, :6].clone()
    cache.select_rows(torch.tensor([1, 3]))
    torch.testing.assert_close(cache.keys[0][:, :, :6], before[[1, 3]])


@pytest.mark.parametrize("arch", ["llama", "qwen2"])
def test_packed_prefill_equals_the_padded_grid(arch):
    """The sampler's prefill on the real tokens only (``packed``) gives the padded forward's hidden states at
    those positions and writes the same keys and values at the real slots."""
    model = _model(arch).eval()
    plan = ff.lean_plan(model)
    ids, mask, _ = _batch("left")
    positions = position_ids_from_mask(mask)
    real = mask.reshape(-1).nonzero().squeeze(-1)
    grid_cache, packed_cache = ff.StaticCache(plan, 16), ff.StaticCache(plan, 16)
    with torch.no_grad():
        grid = ff.lean_hidden(plan, ids, positions, mask, grid_cache)
        packed = ff.lean_hidden(plan, ids, positions, mask, packed_cache, packed=real)
    assert packed.shape == (int(mask.sum()), grid.shape[-1])
    torch.testing.assert_close(packed, grid.reshape(-1, grid.shape[-1])[real], **TOL)
    keep = mask.bool()[:, None, :, None]
    for a, b in zip(grid_cache.keys + grid_cache.values, packed_cache.keys + packed_cache.values):
        torch.testing.assert_close(b[:, :, :12] * keep, a[:, :, :12] * keep, **TOL)


def test_rollouts_reuse_the_kept_store_and_fused_weights_follow_updates():
    """A second rollout of the same model runs on the first one's kept KV store (no new memory) and gives the same
    tokens; after an optimiser step changes the weights in place, the fused q/k/v and gate/up copies are refreshed:
    the sampler's tokens and log-probs are still HF's. The step is a fused AdamW's, which does not bump the
    parameters' version counters."""
    model = _model("llama").eval()
    ids, mask, _ = _batch("left", B=4, T=7)
    ids, mask = ids.repeat(2, 1), mask.repeat(2, 1)

    def both() -> list:
        out = []
        for mode in ("off", "auto"):
            ff.set_fast_forward(mode)
            out.append(sample(model, ids, mask, max_new_tokens=8, eos_token_id=list(range(1, V // 4)), pad_token_id=0,
                              generator=torch.Generator().manual_seed(3)))
        ff.set_fast_forward("auto")
        return out

    hf, lean = both()
    assert torch.equal(lean.input_ids, hf.input_ids)
    store = ff._stores[model]
    again = sample(model, ids, mask, max_new_tokens=8, eos_token_id=list(range(1, V // 4)), pad_token_id=0,
                   generator=torch.Generator().manual_seed(3))
    assert ff._stores[model] is store and torch.equal(again.input_ids, lean.input_ids)
    cache = ff.StaticCache(ff.lean_plan(model), 15)
    with torch.no_grad():
        ff.lean_hidden(ff.lean_plan(model), ids, position_ids_from_mask(mask), mask, cache)
    assert cache._stores[0] is store[0] and cache.keys[0].data_ptr() == store[0].data_ptr()
    assert ff._fused[model] is not None
    opt = torch.optim.AdamW(model.parameters(), lr=0.05, fused=True)
    ids_, mask_, response = _batch("left")
    model.zero_grad()
    sequence_logprobs(model, ids_, mask_, response)[0].sum().backward()
    opt.step()
    hf2, lean2 = both()
    assert not torch.equal(hf2.logprobs, hf.logprobs)  # the step changed the model's samples
    assert torch.equal(lean2.input_ids, hf2.input_ids)
    torch.testing.assert_close(lean2.logprobs, hf2.logprobs, **TOL)


def test_one_rollout_at_a_time_owns_the_kept_store():
    """While a cache holds a model's kept store, another (a rollout in a second thread) gets its own memory and no
    fused weights; released, the store goes to the next. Threads sampling one model at once get what each would
    alone."""
    import threading

    model = _model("llama").eval()
    plan = ff.lean_plan(model)
    ids, mask, _ = _batch("left", B=4, T=7)
    kw = dict(max_new_tokens=8, eos_token_id=list(range(1, V // 4)), pad_token_id=0)
    alone = sample(model, ids, mask, generator=torch.Generator().manual_seed(3), **kw)
    store = ff._stores[model]
    held = ff.StaticCache(plan, 15)
    other = ff.StaticCache(plan, 15)
    with torch.no_grad():
        for cache in (held, other):
            ff.lean_hidden(plan, ids, position_ids_from_mask(mask), mask, cache)
    assert held._stores is store and other._stores is not store and other.fused_weights() is None
    assert held.fused_weights() is not None
    other.release()  # not the owner: nothing to hand on
    again = ff.StaticCache(plan, 15)
    assert again._owned is None  # still held
    held.release()
    assert ff.StaticCache(plan, 15)._owned is not None
    # big enough that the threads' steps interleave (two rollouts sharing one store gave other tokens here)
    ids, mask = ids.repeat(32, 1), mask.repeat(32, 1)
    kw["max_new_tokens"] = 30
    alone = sample(model, ids, mask, generator=torch.Generator().manual_seed(3), **kw)
    results, errors = {}, []

    def run(i: int) -> None:
        try:
            results[i] = [sample(model, ids, mask, generator=torch.Generator().manual_seed(3), **kw).input_ids
                          for _ in range(5)]
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert all(torch.equal(r, alone.input_ids) for rs in results.values() for r in rs)


def test_a_large_store_is_not_kept(monkeypatch):
    monkeypatch.setattr(ff, "_KEPT_STORE_BYTES", 1)
    monkeypatch.setattr(ff, "_FUSED_MAX_BYTES", 1)
    model = _model("llama").eval()
    ids, mask, _ = _batch("left", B=4, T=7)
    hf_tokens = []
    for mode in ("off", "auto"):
        ff.set_fast_forward(mode)
        hf_tokens.append(sample(model, ids, mask, max_new_tokens=6, eos_token_id=[1], pad_token_id=0,
                                generator=torch.Generator().manual_seed(3)).input_ids)
    assert model not in ff._stores and ff._fused[model] is None  # separate projections, a store per rollout
    assert torch.equal(hf_tokens[1], hf_tokens[0])


def test_fallbacks():
    import transformers

    tiny = dict(vocab_size=V, n_embd=16, n_layer=1, n_head=2)
    gpt2 = transformers.GPT2LMHeadModel(transformers.GPT2Config(**tiny))
    assert ff.lean_plan(gpt2) is None
    for cfg in (transformers.GPTNeoXConfig(vocab_size=V, hidden_size=16, num_hidden_layers=1, num_attention_heads=2,
                                           intermediate_size=32),
                transformers.PhiConfig(vocab_size=V, hidden_size=16, num_hidden_layers=1, num_attention_heads=2,
                                       intermediate_size=32),
                transformers.GemmaConfig(vocab_size=V, hidden_size=16, num_hidden_layers=1, num_attention_heads=2,
                                         num_key_value_heads=1, head_dim=8, intermediate_size=32)):
        assert ff.lean_plan(transformers.AutoModelForCausalLM.from_config(cfg)) is None
    # rope scaling, eager-vs-flash attention, gradient checkpointing, peft, a DDP-like wrapper, off
    scaled = _model("llama", rope_parameters={"rope_type": "linear", "factor": 2.0, "rope_theta": 10000.0})
    assert ff.lean_plan(scaled) is None
    ckpt = _model("llama")
    ckpt.activation_checkpointing_enable()
    assert ff.lean_plan(ckpt) is None
    from peft import PromptTuningConfig, get_peft_model

    prompt_tuning = get_peft_model(_model("llama"), PromptTuningConfig(task_type="CAUSAL_LM", num_virtual_tokens=2))
    assert ff.lean_plan(prompt_tuning) is None  # virtual tokens change the forward itself
    for inner in (_model("llama"), _lora("llama"), _classifier("llama")):  # DDP-like: never unwrapped
        wrapper = torch.nn.Module()
        wrapper.module = inner
        assert ff.lean_plan(wrapper) is None
    ids, mask, _ = _batch("right")
    assert ff.classifier_scores(wrapper, ids, mask, position_ids_from_mask(mask)) is None
    patched = _model("llama")
    patched.forward = patched.forward  # what accelerate's mixed-precision prepare does (autocast around it)
    assert ff.lean_plan(patched) is None
    windowed = _model("mistral", sliding_window=8)
    plan = ff.lean_plan(windowed)
    assert plan is not None and not ff.lean_usable(plan, 9) and ff.lean_usable(plan, 8)
    ff.set_fast_forward("off")
    assert ff.lean_plan(_model("llama")) is None
    with pytest.raises(ValueError):
        ff.set_fast_forward("fast")


@pytest.mark.parametrize("variant", ["eager", "bf16"])
def test_eager_attention_and_bf16_weights_equal_hf(variant):
    """An eager-attention model (the lean path uses SDPA: the same math) and bf16 weights (the frozen references
    of ``--ref_dtype bf16``: RMSNorm in float32 then cast back, as HF's) give HF's numbers."""
    model = _model("llama", attn="eager") if variant == "eager" else _model("qwen2").to(torch.bfloat16)
    assert ff.lean_plan(model) is not None
    ids, mask, response = _batch("left")
    out = []
    for mode in ("off", "auto"):
        ff.set_fast_forward(mode)
        with torch.no_grad():
            out.append(sequence_logprobs(model, ids, mask, response)[0])
    torch.testing.assert_close(out[1], out[0], **TOL)


@pytest.mark.parametrize("gqa", [False, True])
@pytest.mark.parametrize("masking", ["causal", "mask"])
def test_half_precision_training_attention_equals_sdpa(gqa, masking):
    """The explicit attention that bf16 training on CPU runs (SDPA's bf16 backward is slow there) gives SDPA's
    values and gradients: bf16 inputs against SDPA on float64 copies, to bf16's precision."""
    g = torch.Generator().manual_seed(3)
    B, H, T, D = 2, 4, 7, 8
    KV = 2 if gqa else H
    q, k, v = (torch.randn(B, n, T, D, generator=g) for n in (H, KV, KV))
    mask = None
    if masking == "mask":  # left padding: row 1's first two keys are padding; a padding query sees itself
        keys = torch.ones(B, T, dtype=torch.bool)
        keys[1, :2] = False
        i = torch.arange(T)
        mask = ((i[None, :] <= i[:, None]) & keys[:, None, None, :]) | (i[None, :] == i[:, None])
    half = [t.to(torch.bfloat16).requires_grad_() for t in (q, k, v)]
    full = [t.detach().double().requires_grad_() for t in half]
    out = ff._attention(*half, mask, masking == "causal", D ** -0.5, gqa, explicit=True)
    want = torch.nn.functional.scaled_dot_product_attention(*full, attn_mask=mask, is_causal=masking == "causal",
                                                            scale=D ** -0.5, enable_gqa=gqa)
    assert out.dtype == torch.bfloat16
    _half_matches_float64(out, want, half, full, g, grad_tol=5e-2)


def _half_matches_float64(out, want, half, full, g, grad_tol):
    """bf16 ``out`` (of the bf16 inputs ``half``) against float64 ``want`` (of their float64 copies ``full``),
    to bf16's precision; then the inputs' gradients of one random projection of each, to ``grad_tol``."""
    torch.testing.assert_close(out.double(), want, rtol=2e-2, atol=2e-2)
    w = torch.randn(out.shape, generator=g)
    (out.float() * w).sum().backward()
    (want * w.double()).sum().backward()
    for a, b in zip(half, full):
        torch.testing.assert_close(a.grad.double(), b.grad, rtol=grad_tol, atol=grad_tol)


@pytest.mark.parametrize("S", [3, 12, 13, 20])
def test_decode_attention_equals_naive_loop(S):
    """A decode step's attention (one query per row; grouped-query heads; an additive padding bias) on both of
    its paths, products-and-sums below 13 keys and batched matmuls from 13, against softmax attention written
    as loops over rows, heads and keys."""
    import math

    g = torch.Generator().manual_seed(S)
    B, H, KV, D = 3, 4, 2, 8
    q, k, v = torch.randn(B, H, 1, D, generator=g), torch.randn(B, KV, S, D, generator=g), \
        torch.randn(B, KV, S, D, generator=g)
    pad = torch.zeros(B, S, dtype=torch.bool)
    pad[1, :2] = True  # row 1's first two keys are left padding
    bias = torch.zeros(B, 1, S).masked_fill(pad[:, None], float("-inf")).repeat_interleave(KV, dim=0)
    out = ff._decode_attention(q, k, v, bias, scale=D ** -0.5)
    want = torch.zeros(B, H, 1, D)
    for b in range(B):
        for h in range(H):
            kv = h // (H // KV)
            scores = [float(q[b, h, 0] @ k[b, kv, s]) / math.sqrt(D) if not pad[b, s] else -math.inf
                      for s in range(S)]
            top = max(scores)
            weights = [math.exp(x - top) for x in scores]
            for s in range(S):
                want[b, h, 0] += weights[s] / sum(weights) * v[b, kv, s]
    torch.testing.assert_close(out, want, **TOL)


def test_read_rows_after_a_full_last_layer_equal_hf(monkeypatch):
    """A last layer that draws random numbers (a LoRA dropout in training) runs in full and is read after; on the
    rollout's packed prefill and on kept log-prob positions that gives HF's tokens and log-probs (forced here on
    a dropout-free model, so the two forwards are comparable)."""
    model = _model("llama").eval()
    ids, mask, response = _batch("left", B=4, T=7)
    monkeypatch.setattr(ff, "_draws_randomness", lambda module: True)
    out = []
    for mode in ("off", "auto"):
        ff.set_fast_forward(mode)
        r = sample(model, ids, mask, max_new_tokens=6, eos_token_id=[1], pad_token_id=0, do_sample=False)
        out.append((r.input_ids, sequence_logprobs(model, ids, mask, response)[0]))
    assert torch.equal(out[0][0], out[1][0])
    torch.testing.assert_close(out[1][1], out[0][1], **TOL)


def test_sampler_elementwise_forms_are_exact():
    """The sampler's forms of RMSNorm (no gradients, float32) and of the rotary embedding (sin's first half
    negated in the table, a roll instead of rotate_half) give the training forms' values bit for bit."""
    g = torch.Generator().manual_seed(5)
    x, w = torch.randn(6, 1, 32, generator=g), torch.randn(32, generator=g)
    with torch.enable_grad():
        plain = ff._rms_norm(x, w, 1e-6)
    with torch.no_grad():
        assert torch.equal(ff._rms_norm(x, w, 1e-6), plain)
    qk = torch.randn(6, 1, 3, 32, generator=g)
    cos, sin = torch.randn(6, 1, 1, 32, generator=g), torch.randn(6, 1, 1, 32, generator=g)
    signed = torch.cat((-sin[..., :16], sin[..., 16:]), dim=-1)
    assert torch.equal(ff._rope_signed(qk, cos, signed), ff._rope(qk, cos, sin))


def test_silu_gate_equals_autograd():
    """The SiLU gate that training runs (its backward recomputes the SiLU) gives autograd's ``silu(gate) * up``
    values and gradients: bf16 inputs against float64 copies, to bf16's precision; float32 inputs exactly
    autograd's (the same kernels on the same inputs)."""
    g = torch.Generator().manual_seed(4)
    gate, up = (torch.randn(3, 5, 16, generator=g) * 3 for _ in range(2))
    half = [t.to(torch.bfloat16).requires_grad_() for t in (gate, up)]
    full = [t.detach().double().requires_grad_() for t in half]
    out = ff._silu_gate(*half)
    assert out.grad_fn is not None and type(out.grad_fn).__name__ == "_SiluGateBackward"
    want = torch.nn.functional.silu(full[0]) * full[1]
    _half_matches_float64(out, want, half, full, g, grad_tol=3e-2)
    ours = [t.clone().requires_grad_() for t in (gate, up)]
    plain = [t.clone().requires_grad_() for t in (gate, up)]
    out, ref = ff._silu_gate(*ours), torch.nn.functional.silu(plain[0]) * plain[1]
    assert type(out.grad_fn).__name__ == "_SiluGateBackward" and torch.equal(out, ref)
    w = torch.randn(out.shape, generator=g)
    (out * w).sum().backward()
    (ref * w).sum().backward()
    for a, b in zip(ours, plain):
        assert torch.equal(a.grad, b.grad)


def test_accelerate_bf16_model_runs_lean_under_autocast():
    """``--precision bf16``: accelerate patches the prepared model's forward (autocast + float32 outputs). Under
    the engine's ``accelerator.autocast()`` the lean forward runs it (HF's values and gradients to bf16's
    precision, float32 logits); outside autocast the patched forward is HF's to run."""
    from accelerate import Accelerator
    from accelerate.state import AcceleratorState, GradientState

    AcceleratorState._reset_state(reset_partial_state=False)  # as rlhf.engine.start_run: earlier tests' precision
    GradientState._reset_state()
    model = Accelerator(mixed_precision="bf16", cpu=True).prepare(_model("llama").train())
    AcceleratorState._reset_state(reset_partial_state=False)  # leave no bf16 state to later tests
    GradientState._reset_state()
    plan = ff.lean_plan(model)
    assert plan is not None and ff._amp_patched(model)
    assert not ff.lean_usable(plan, 12)  # no autocast active: the patched forward is the one that casts
    ids, mask, response = _batch("left")
    out = []
    for mode in ("off", "auto"):
        ff.set_fast_forward(mode)
        model.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            if mode == "auto":
                assert ff.lean_usable(plan, 12)
            logits = ff.causal_lm_logits(model, ids, mask, position_ids_from_mask(mask))
            lp = sequence_logprobs(model, ids, mask, response)[0]
        assert logits.dtype == torch.float32
        lp.sum().backward()
        out.append((logits.detach(), lp.detach(), [p.grad.clone() for p in model.parameters()]))
    real = mask.bool()
    torch.testing.assert_close(out[1][0][real], out[0][0][real], rtol=3e-2, atol=3e-2)
    torch.testing.assert_close(out[1][1], out[0][1], rtol=3e-2, atol=3e-2)
    for a, b in zip(out[1][2], out[0][2]):
        torch.testing.assert_close(a, b, rtol=5e-2, atol=5e-2)


def test_environment_off_wins_over_a_configs_auto(monkeypatch):
    """``RLHF_FAST_FORWARD=off`` switches the lean forward off even where a training config applies its default
    ``fast_forward: auto`` (start_run calls set_fast_forward(cfg.fast_forward))."""
    monkeypatch.setenv("RLHF_FAST_FORWARD", "off")
    ff.set_fast_forward("auto")
    try:
        assert ff.lean_plan(_model("llama")) is None
    finally:
        monkeypatch.delenv("RLHF_FAST_FORWARD")
        ff.set_fast_forward("auto")
    assert ff.lean_plan(_model("llama")) is not None


def test_a_planned_model_can_be_freed():
    """The plan cache must not keep a model alive: full DPO frees its frozen reference after the pre-pass, and a
    plan holding the model strongly kept those weights resident (+0.45 GiB peak RSS on the 135M shape)."""
    import gc
    import weakref

    model = _model("llama")
    assert ff.lean_plan(model) is not None
    alive = weakref.ref(model)
    del model
    gc.collect()
    assert alive() is None


def _lora(arch: str, dropout: float = 0.0, **model_over):
    from peft import LoraConfig, get_peft_model

    # init_lora_weights=False: a random B, so the adapter changes the outputs (peft's default B = 0 would not)
    cfg = LoraConfig(r=4, lora_alpha=8, lora_dropout=dropout, target_modules="all-linear", init_lora_weights=False)
    torch.manual_seed(5)
    return get_peft_model(_model(arch, **model_over), cfg)


def _both_seeded(model, fn):
    """:func:`_both` with the same RNG state per mode (LoRA dropout draws the same masks in the same order)."""
    out = []
    for mode in ("off", "auto"):
        ff.set_fast_forward(mode)
        torch.manual_seed(11)
        model.zero_grad(set_to_none=True)
        value = fn()
        value.sum().backward()
        out.append((value.detach(), [p.grad.clone() for p in model.parameters() if p.requires_grad]))
    return out


@pytest.mark.parametrize("arch", ["llama", "qwen2"])
@pytest.mark.parametrize("dropout", [0.0, 0.2])
def test_lora_model_equal_peft_forward(arch, dropout):
    """Adapter on, training (dropout included): the lean path's log-probs and every LoRA gradient equal peft's."""
    model = _lora(arch, dropout).train()
    assert ff.lean_plan(model) is not None
    ids, mask, response = _batch("left")
    (hf, hf_g), (lean, lean_g) = _both_seeded(model, lambda: sequence_logprobs(model, ids, mask, response)[0])
    torch.testing.assert_close(lean, hf, **TOL)
    assert len(lean_g) == len(hf_g) > 0
    for a, b in zip(lean_g, hf_g):
        torch.testing.assert_close(a, b, **TOL)
    # the adapter matters here: with it the log-probs differ from the base model's
    from rlhf.adapters import AdapterDisabled

    assert not torch.allclose(AdapterDisabled(model.eval())(input_ids=ids, attention_mask=mask).logits[mask.bool()],
                              model(input_ids=ids, attention_mask=mask).logits[mask.bool()], atol=1e-3)


@pytest.mark.parametrize("base", ["fp32", "bf16"])
def test_lora_under_bf16_autocast_equals_peft(base):
    """``--precision bf16`` with LoRA: the lean path's LoRA update (one ``addmm`` per layer, its input cast once)
    gives peft's log-probs and adapter gradients to bf16's precision, with the frozen base weights in fp32 or
    kept in bf16 (``peft.base_dtype``); and bf16-kept base weights change nothing under autocast: the same
    numbers as fp32 ones, bit for bit."""
    from rlhf.adapters import store_base_weights

    ids, mask, response = _batch("left")
    results = {}
    for stored in ("fp32", base):
        model = _lora("llama").train()
        if stored == "bf16":
            assert store_base_weights(model, torch.bfloat16) > 0
        for mode in ("off", "auto"):
            ff.set_fast_forward(mode)
            model.zero_grad(set_to_none=True)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                lp, m = sequence_logprobs(model, ids, mask, response)
            (lp.float() * m).sum().backward()
            results[stored, mode] = ((lp.float() * m).detach(),
                                     [p.grad.clone() for p in model.parameters() if p.requires_grad])
    (hf, hf_g), (lean, lean_g) = results["fp32", "off"], results[base, "auto"]
    torch.testing.assert_close(lean, hf, rtol=2e-2, atol=3e-2)
    for a, b in zip(lean_g, hf_g):
        torch.testing.assert_close(a, b, rtol=5e-2, atol=5e-2 * b.abs().max().item())
    for mode in ("off", "auto"):  # bf16-kept weights: autocast casts fp32 ones to these very values
        assert torch.equal(results[base, mode][0], results["fp32", mode][0])


def test_lora_adapter_disabled_and_merged_equal_base_and_peft():
    """The reference (``AdapterDisabled``: adapter off, no gradients) through the lean path gives the base
    model's numbers; after ``merge_adapter`` the lean path gives the merged model's (= the adapter model's)."""
    from rlhf.adapters import AdapterDisabled

    model = _lora("llama").eval()
    ids, mask, response = _batch("right")
    ref = AdapterDisabled(model)
    out = {}
    for mode in ("off", "auto"):
        ff.set_fast_forward(mode)
        lp, m = sequence_logprobs(ref, ids, mask, response)
        out[mode, "ref"] = lp * m  # (values at padding are unused and differ: the lean path drops a right-pad mask)
        with torch.no_grad():
            out[mode, "adapter"] = sequence_logprobs(model, ids, mask, response)[0]
    assert not out["auto", "ref"].requires_grad
    torch.testing.assert_close(out["auto", "ref"], out["off", "ref"], **TOL)
    torch.testing.assert_close(out["auto", "adapter"], out["off", "adapter"], **TOL)
    base = model.get_base_model()
    ff.set_fast_forward("off")
    with model.disable_adapter(), torch.no_grad():
        lp, m = sequence_logprobs(base, ids, mask, response)
        torch.testing.assert_close(out["auto", "ref"], lp * m, **TOL)
    assert not torch.allclose(out["auto", "ref"], out["auto", "adapter"], atol=1e-3)
    model.merge_adapter()
    ff.set_fast_forward("auto")
    with torch.no_grad():
        merged = sequence_logprobs(model, ids, mask, response)[0]
    torch.testing.assert_close(merged, out["off", "adapter"], **TOL)


def test_lora_sampler_gives_peft_tokens():
    model = _lora("llama").eval()
    ids, mask, _ = _batch("left", B=4, T=7)
    out = []
    for mode in ("off", "auto"):
        ff.set_fast_forward(mode)
        out.append(sample(model, ids, mask, max_new_tokens=6, eos_token_id=[1], pad_token_id=0, do_sample=True,
                          generator=torch.Generator().manual_seed(3)))
    assert torch.equal(out[1].input_ids, out[0].input_ids)
    torch.testing.assert_close(out[1].logprobs, out[0].logprobs, **TOL)


def _classifier(arch: str, lora: bool = False):
    import transformers

    cls = {"llama": transformers.LlamaConfig, "qwen2": transformers.Qwen2Config}[arch]
    cfg = cls(vocab_size=V, hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
              num_key_value_heads=2, max_position_embeddings=64, pad_token_id=0, eos_token_id=1, num_labels=1)
    torch.manual_seed(0)
    model = transformers.AutoModelForSequenceClassification.from_config(cfg, dtype=torch.float32,
                                                                         attn_implementation="sdpa")
    if lora:
        from peft import LoraConfig, get_peft_model

        torch.manual_seed(5)
        model = get_peft_model(model, LoraConfig(r=4, lora_alpha=8, target_modules="all-linear", task_type="SEQ_CLS",
                                                 init_lora_weights=False))
    return model


@pytest.mark.parametrize("arch,lora", [("llama", False), ("qwen2", False), ("llama", True)])
@pytest.mark.parametrize("side", ["right", "left"])
def test_reward_scores_and_gradients_equal_hf(arch, lora, side):
    """A reward model (``*ForSequenceClassification``, LoRA or not): the lean path's scores at HF's pooled
    position, and the gradients of every trained parameter, equal HF's."""
    from rlhf.reward_model import reward_scores

    model = _classifier(arch, lora).train()
    assert ff.lean_plan(model) is not None and ff.lean_plan(model).head == "score"
    ids, mask, _ = _batch(side)
    (hf, hf_g), (lean, lean_g) = _both_seeded(model, lambda: reward_scores(model, ids, mask))
    assert ff.classifier_scores(model, ids, mask, position_ids_from_mask(mask)) is not None
    torch.testing.assert_close(lean, hf, **TOL)
    assert len(lean_g) == len(hf_g) > 0
    for a, b in zip(lean_g, hf_g):
        torch.testing.assert_close(a, b, **TOL)


@pytest.mark.parametrize("lora", [False, True])
def test_shared_prompt_pair_rewards_equal_hf(lora):
    """Reward training's one-row pair layout: the head read at both responses' last tokens equals HF's forward
    (whose per-position head output the HF path reads through a hook), values and gradients."""
    from rlhf.commands.reward import pair_rewards

    model = _classifier("llama", lora).train()
    batch = _pair_batch()
    (hf, hf_g), (lean, lean_g) = _both_seeded(model, lambda: torch.stack(pair_rewards(model, batch)))
    torch.testing.assert_close(lean, hf, **TOL)
    for a, b in zip(lean_g, hf_g):
        torch.testing.assert_close(a, b, **TOL)


def test_classifier_not_run_as_causal_lm_and_back():
    """A reward model never takes the causal-LM lean path (it has no LM head) and a causal LM never the
    classifier one: each falls back rather than reading the wrong head."""
    ids, mask, _ = _batch("right")
    assert ff.classifier_scores(_model("llama"), ids, mask, position_ids_from_mask(mask)) is None
    ff.set_fast_forward("off")
    assert ff.classifier_scores(_classifier("llama"), ids, mask, position_ids_from_mask(mask)) is None


@pytest.mark.parametrize("kind", ["plain", "lora"])
def test_a_model_changed_after_its_plan_runs_its_own_forward(kind):
    """The plan is made once per model, but a model patched in place afterwards (accelerate's mixed-precision
    forward, FSDP2's class swap and hooks) must run its own forward: checked per call."""
    model = (_model("llama") if kind == "plain" else _lora("llama")).eval()
    ids, mask, _ = _batch("right")
    pos = position_ids_from_mask(mask)
    assert ff.lean_usable(ff.lean_plan(model), ids.shape[1])
    calls = []
    inner_forward = model.forward

    def patched(*args, **kwargs):
        calls.append(1)
        return inner_forward(*args, **kwargs)

    model.forward = patched
    with torch.no_grad():
        ff.causal_lm_logits(model, ids, mask, pos)
    assert calls == [1]
    del model.forward
    handle = model.register_forward_pre_hook(lambda module, args: calls.append(2))
    with torch.no_grad():
        ff.causal_lm_logits(model, ids, mask, pos)
    assert calls == [1, 2]
    handle.remove()
    assert ff.lean_usable(ff.lean_plan(model), ids.shape[1])
