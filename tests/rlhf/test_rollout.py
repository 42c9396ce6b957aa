"""The KV-cache sampler (rlhf.rollout): agrees with model.generate, returns exact log-probs, masks end at EOS."""

from __future__ import annotations

import pytest
import torch

from rlhf.rollout import decode_responses, encode_prompts, filter_logits, sample
from rlhf.sequence import forward_logits, gather_token_logprobs

PROMPTS = ["the movie was", "i thought the acting was", "honestly , the plot", "i", "the soundtrack was"]


@pytest.fixture(scope="module")
def tokenizer():
    from rlhf.tasks.sentiment import build_tokenizer

    return build_tokenizer()


def _tiny(tokenizer, arch="llama", eos_bias=0.0):
    from rlhf.models import build_tiny_lm

    model = build_tiny_lm(tokenizer, arch, hidden_size=32, num_layers=2, num_heads=2, intermediate_size=64, seed=0)
    model.eval()
    if eos_bias:
        # Raise the EOS logit so rows finish at different steps (exercises stopping and batch compaction).
        eos = tokenizer.eos_token_id

        def hook(_module, _inputs, logits):
            bias = torch.zeros(logits.shape[-1])
            bias[eos] = eos_bias
            return logits + bias

        model.get_output_embeddings().register_forward_hook(hook)
    return model


def _generate(model, tokenizer, ids, attn, **kw):
    return model.generate(input_ids=ids, attention_mask=attn, eos_token_id=tokenizer.eos_token_id,
                          pad_token_id=tokenizer.pad_token_id, **kw)


def _ids(tokenizer, n=2):
    return encode_prompts(tokenizer, PROMPTS * n)


@pytest.mark.parametrize("arch", ["llama", "gpt2"])
@pytest.mark.parametrize("compact", [True, False])
def test_greedy_equals_generate(tokenizer, arch, compact):
    # Random tiny models have logits within ~0.1 of each other: a 0.35 EOS bias makes greedy rows stop at
    # different steps.
    model = _tiny(tokenizer, arch, eos_bias=0.35)
    ids, attn, _ = _ids(tokenizer)
    r = sample(model, ids, attn, max_new_tokens=12, eos_token_id=tokenizer.eos_token_id,
               pad_token_id=tokenizer.pad_token_id, do_sample=False, compact=compact)
    g = _generate(model, tokenizer, ids, attn, max_new_tokens=12, do_sample=False)
    lengths = r.lengths.tolist()
    assert min(lengths) < max(lengths), "the fixture should make rows finish at different steps"
    # generate may run one step further only when it stops on max length; the prefix must agree exactly.
    assert torch.equal(r.input_ids, g[:, : r.input_ids.shape[1]])
    assert (g[:, r.input_ids.shape[1]:] == tokenizer.pad_token_id).all()


def test_sampling_equals_generate_under_same_seed(tokenizer):
    # compact=False keeps the batch shape and draw="multinomial" is generate's draw, so the RNG is consumed
    # exactly as generate consumes it.
    model = _tiny(tokenizer, eos_bias=2.0)
    ids, attn, _ = _ids(tokenizer)
    kw = dict(temperature=0.7, top_k=20, top_p=0.9)
    for seed in range(3):
        torch.manual_seed(seed)
        r = sample(model, ids, attn, max_new_tokens=10, eos_token_id=tokenizer.eos_token_id,
                   pad_token_id=tokenizer.pad_token_id, compact=False, draw="multinomial", **kw)
        torch.manual_seed(seed)
        g = _generate(model, tokenizer, ids, attn, max_new_tokens=10, do_sample=True, **kw)
        assert torch.equal(r.input_ids, g[:, : r.input_ids.shape[1]])


@pytest.mark.parametrize("temperature", [1.0, 0.7])
def test_sampling_logprobs_equal_fresh_forward(tokenizer, temperature):
    model = _tiny(tokenizer, eos_bias=3.0)
    ids, attn, _ = _ids(tokenizer)
    gen = torch.Generator().manual_seed(0)
    r = sample(model, ids, attn, max_new_tokens=12, eos_token_id=tokenizer.eos_token_id,
               pad_token_id=tokenizer.pad_token_id, temperature=temperature, top_k=30, generator=gen)
    with torch.no_grad():
        logits = forward_logits(model, r.input_ids, r.attention_mask) / temperature
    fresh = gather_token_logprobs(logits, r.input_ids)[:, r.prompt_length - 1:]
    assert fresh.shape == r.logprobs.shape
    mask = r.token_mask
    torch.testing.assert_close(fresh * mask, r.logprobs, atol=1e-5, rtol=1e-5)
    assert (r.logprobs[mask == 0] == 0).all()


def test_masks_end_at_first_eos_and_loop_stops_early(tokenizer):
    model = _tiny(tokenizer, eos_bias=6.0)
    eos, pad = tokenizer.eos_token_id, tokenizer.pad_token_id
    ids, attn, _ = _ids(tokenizer)
    r = sample(model, ids, attn, max_new_tokens=40, eos_token_id=eos, pad_token_id=pad,
               generator=torch.Generator().manual_seed(1))
    P, L = r.prompt_length, r.response_ids.shape[1]
    assert L < 40, "every row emitted EOS, so the loop must stop before max_new_tokens"
    assert r.ended_with_eos(eos).all()
    for b in range(ids.shape[0]):
        resp = r.response_ids[b].tolist()
        end = resp.index(eos)
        expect = [1] * (end + 1) + [0] * (L - end - 1)
        assert r.response_mask[b, P:].tolist() == expect
        assert all(t == pad for t in resp[end + 1:])
        assert r.attention_mask[b, P:].tolist() == expect
    assert torch.equal(r.attention_mask[:, :P], attn)
    assert (r.response_mask[:, :P] == 0).all()
    texts = decode_responses(tokenizer, r)
    assert all("<eos>" not in t and "<pad>" not in t for t in texts)


def test_rows_without_eos_keep_every_token(tokenizer):
    model = _tiny(tokenizer, eos_bias=-50.0)  # EOS never sampled
    ids, attn, _ = _ids(tokenizer, n=1)
    r = sample(model, ids, attn, max_new_tokens=7, eos_token_id=tokenizer.eos_token_id,
               pad_token_id=tokenizer.pad_token_id, generator=torch.Generator().manual_seed(0))
    assert r.response_ids.shape[1] == 7
    assert (r.token_mask == 1).all() and not r.ended_with_eos(tokenizer.eos_token_id).any()


def test_encode_prompts_left_pads_and_truncates_from_the_left(tokenizer):
    ids, attn, n_trunc = encode_prompts(tokenizer, ["i", "the movie was"], max_prompt_length=2)
    assert n_trunc == 1
    pad = tokenizer.pad_token_id
    assert ids[0, 0] == pad and attn[0].tolist() == [0, 1]
    assert attn[1].tolist() == [1, 1]
    assert tokenizer.decode(ids[1]) == "movie was"


def test_filter_logits_matches_transformers_warpers():
    from transformers.generation.logits_process import TopKLogitsWarper, TopPLogitsWarper

    torch.manual_seed(0)
    scores = torch.randn(6, 50)
    ours = filter_logits(scores, top_k=10, top_p=0.8)
    theirs = TopPLogitsWarper(0.8)(None, TopKLogitsWarper(10)(None, scores))
    assert torch.equal(torch.isinf(ours), torch.isinf(theirs))
    torch.testing.assert_close(ours[~torch.isinf(ours)], theirs[~torch.isinf(theirs)])


def test_inverse_cdf_draws_follow_the_distribution():
    from rlhf.rollout import draw_tokens

    probs = torch.tensor([[0.0, 0.5, 0.2, 0.3, 0.0], [0.1, 0.0, 0.0, 0.0, 0.9]])
    gen = torch.Generator().manual_seed(0)
    n = 20000
    draws = draw_tokens(probs.repeat(n, 1), gen).view(n, 2)
    for row in range(2):
        freq = torch.bincount(draws[:, row], minlength=5).float() / n
        assert (freq[probs[row] == 0] == 0).all()  # zero-probability tokens are never drawn
        torch.testing.assert_close(freq, probs[row], atol=0.015, rtol=0)
