"""--gradient_checkpointing takes effect in PPO's update (issue 14), without turning dropout on.

transformers checkpoints a decoder layer only when the layer is in train mode with gradients enabled; PPO keeps
its policy in eval mode (rollout, old and new log-probs from one function), so the update runs inside
:func:`rlhf.adapters.checkpointing_mode` with every dropout at p = 0. The model here has attention dropout 0.1,
so a train mode that left dropout on would change the log-probs.
"""

from __future__ import annotations

import json

import pytest
import torch

from cli.main import main
from tests.rlhf.tiny_models import build_model, build_tokenizers, write_rows


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("ppo_gc")
    tok = build_tokenizers(root)["plain"]
    return build_model("llama", tok, root / "llama", attention_dropout=0.1).path


def _logprob_grads(model_dir, gc: bool):
    from rlhf.adapters import checkpointing_mode
    from rlhf.commands.ppo import PPOConfig, load_models

    cfg = PPOConfig(model=str(model_dir), reward_model="rlhf.tasks.sentiment:gold_judge", algo="rloo",
                    num_samples_per_prompt=2, gradient_checkpointing=gc)
    tokenizer, model, _ = load_models(cfg, "cpu", write=False)
    calls = []
    layers = [m for m in model.modules() if hasattr(m, "_gradient_checkpointing_func")]
    for layer in layers:  # count the checkpointed layer calls
        inner = layer._gradient_checkpointing_func
        layer._gradient_checkpointing_func = lambda *a, _f=inner, **k: calls.append(1) or _f(*a, **k)
    ids = torch.tensor([tokenizer.encode("the movie was great and the acting was fine")])
    with checkpointing_mode(model, gc):
        logits, _ = model(ids, torch.ones_like(ids))
        logprobs = torch.log_softmax(logits[:, :-1], -1).gather(-1, ids[:, 1:, None]).squeeze(-1)
        logprobs.sum().backward()
    assert not any(m.training for m in model.modules())  # eval mode again after the update
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    return logprobs.detach(), grads, len(calls), len(layers)


def test_checkpointing_is_active_in_the_update_and_gives_the_plain_gradients(model_dir):
    plain_lp, plain_grads, plain_calls, _ = _logprob_grads(model_dir, gc=False)
    gc_lp, gc_grads, gc_calls, _ = _logprob_grads(model_dir, gc=True)
    assert plain_calls == 0 and gc_calls >= 2  # both decoder layers checkpointed (none without the flag)
    torch.testing.assert_close(gc_lp, plain_lp, rtol=0, atol=1e-6)  # dropout stayed off in train mode
    assert plain_grads.keys() == gc_grads.keys() and plain_grads
    for name in plain_grads:
        torch.testing.assert_close(gc_grads[name], plain_grads[name], rtol=1e-5, atol=1e-6, msg=name)


def test_ppo_cli_checkpoints_during_the_update(model_dir, tmp_path, monkeypatch):
    import transformers.modeling_utils as mu

    calls = []
    inner = mu.checkpoint
    monkeypatch.setattr(mu, "checkpoint", lambda *a, **k: calls.append(1) or inner(*a, **k))
    prompts = write_rows(tmp_path / "prompts.jsonl", [{"prompt": p} for p in ["the movie was", "i thought the plot"]])
    argv = ["ppo", "--model", str(model_dir), "--reward_model", "rlhf.tasks.sentiment:gold_judge", "--output_dir",
            str(tmp_path / "ppo"), "--train_prompts", str(prompts), "--algo", "ppo", "--critic", "value_head",
            "--minibatch_size", "2", "--ppo_epochs", "1", "--max_new_tokens", "4", "--max_steps", "1",
            "--batch_size", "2", "--threads", "1", "--tensorboard", "false", "--gradient_checkpointing", "true"]
    assert main(argv) == 0
    assert calls  # the update's forward ran through torch.utils.checkpoint
    assert json.loads((tmp_path / "ppo" / "summary.json").read_text())["steps"] == 1
