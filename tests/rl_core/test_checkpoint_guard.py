"""rl_core.infra.checkpoint (atomic, verified, rotated checkpoint directories) and rl_core.infra.guard (the one
non-finite guard), on their own: no model, no accelerate."""

from __future__ import annotations

import errno
import math

import pytest
import torch

from rl_core.infra.checkpoint import (
    begin_checkpoint,
    checkpoint_step,
    discard_partial,
    latest_checkpoint,
    list_checkpoints,
    prune_checkpoints,
    seal_checkpoint,
    step_dir,
    usable_checkpoint,
    write_checkpoint,
)
from rl_core.infra.config import UserError
from rl_core.infra.guard import (
    NonFiniteError,
    NonFiniteGuard,
    check_finite_parameters,
    clip_grad_norm_,
    guarded_clip_grad_norm,
)
from rl_core.infra.runs import MANIFEST_FILE, discard_partial_writes


def _write(text: str):
    return lambda d: (d / "state.txt").write_text(text)


def test_write_checkpoint_seals_renames_and_prunes(tmp_path):
    root = tmp_path / "checkpoints"
    paths = [write_checkpoint(root, s, _write(f"step {s}"), keep=2, what="t") for s in (1, 2, 3)]
    assert paths[-1] == step_dir(root, 3) and paths[-1].name == "step-0000003"
    assert [checkpoint_step(p) for p in list_checkpoints(root)] == [2, 3]  # rotated to the newest two
    assert (paths[-1] / MANIFEST_FILE).is_file() and (paths[-1] / "state.txt").read_text() == "step 3"
    assert not list(root.glob(".tmp-*"))
    assert latest_checkpoint(root) == paths[-1] == usable_checkpoint(root)
    # the same step again replaces it
    write_checkpoint(root, 3, _write("again"), keep=2, what="t")
    assert (step_dir(root, 3) / "state.txt").read_text() == "again"


def test_usable_checkpoint_passes_over_damaged_ones(tmp_path, capsys):
    root = tmp_path / "checkpoints"
    for s in (1, 2, 3):
        write_checkpoint(root, s, _write(f"step {s}"), keep=5, what="t")
    (step_dir(root, 3) / "state.txt").write_text("step 9")  # same size, other bytes
    (step_dir(root, 2) / MANIFEST_FILE).unlink()  # never sealed
    assert usable_checkpoint(root) == step_dir(root, 1)
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all(line.startswith("warning: checkpoint ") for line in err)
    assert "does not match its checksum" in err[0] and "no manifest.json" in err[1]
    assert usable_checkpoint(tmp_path / "none") is None


def test_a_failed_write_leaves_earlier_checkpoints_and_says_so(tmp_path):
    root = tmp_path / "checkpoints"
    write_checkpoint(root, 1, _write("one"), keep=2, what="t")

    def full_disk(d):
        (d / "half").write_text("x")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(UserError, match=r"^t: could not write checkpoint .*step-0000002 \(No space left on device; [0-9.]+ \w+ free there\); "
                                        r"the last checkpoint .*step-0000001 is intact$"):
        write_checkpoint(root, 2, full_disk, keep=2, what="t")
    assert [p.name for p in root.iterdir()] == ["step-0000001"]


def test_partial_directories_are_discarded_and_never_listed(tmp_path):
    root = tmp_path / "checkpoints"
    tmp = begin_checkpoint(root, 4)
    (tmp / "x").write_text("x")
    assert list_checkpoints(root) == [] and usable_checkpoint(root) is None
    discard_partial(root)
    assert not tmp.exists()
    # the step-by-step API gives the same result as write_checkpoint
    tmp = begin_checkpoint(root, 5)
    (tmp / "x").write_text("x")
    final = seal_checkpoint(tmp, step_dir(root, 5))
    prune_checkpoints(root, 1)
    assert usable_checkpoint(root) == final and not tmp.exists()


def test_partial_atomic_writes_are_discarded_and_nothing_else(tmp_path):
    """A kill between atomic_write_text's write and rename leaves its mkstemp file; a run's start removes exactly
    those (the file named as mkstemp names it), not the files they were replacing or other ``.tmp`` names."""
    import os
    import tempfile

    (tmp_path / "eval").mkdir()
    fd, left = tempfile.mkstemp(dir=tmp_path / "eval", prefix=".step-0000002.jsonl.", suffix=".tmp")
    os.close(fd)
    kept = [tmp_path / "eval" / "step-0000001.jsonl", tmp_path / "notes.tmp", tmp_path / ".short.ab.tmp"]
    for p in kept:
        p.write_text("x")
    (tmp_path / ".tmp-step-0000003").mkdir()  # a partial checkpoint: discard_partial's, not this function's
    discard_partial_writes(tmp_path)
    assert not os.path.exists(left)
    assert all(p.exists() for p in kept) and (tmp_path / ".tmp-step-0000003").is_dir()
    discard_partial_writes(tmp_path / "missing")  # no directory yet: nothing to do


def test_guard_skips_counts_and_stops():
    warnings: list[str] = []
    guard = NonFiniteGuard("sft", "skip", max_consecutive=3, warn=warnings.append)
    guard.skip_or_stop("loss", where="step 1")
    guard.ok()
    guard.skip_or_stop("loss", where="step 3")
    guard.skip_or_stop("loss", where="step 4")
    assert guard.skipped == 3 and guard.consecutive == 2
    assert warnings == [f"warning: sft: non-finite loss at step {s}; update skipped" for s in (1, 3, 4)]
    with pytest.raises(NonFiniteError, match=r"^sft: 3 non-finite updates in a row, the last at step 5; lower lr"):
        guard.skip_or_stop("loss", where="step 5")
    stop = NonFiniteGuard("dpo", "stop", warn=warnings.append)
    with pytest.raises(NonFiniteError, match=r"^dpo: non-finite loss at step 2; the last good checkpoint is c; "
                                             r"lower lr or set on_nonfinite: skip$"):
        stop.skip_or_stop("loss", where="step 2", hint="; the last good checkpoint is c")
    restored = NonFiniteGuard("sft")
    restored.load_state_dict(guard.state_dict())
    assert restored.skipped == 4 and restored.consecutive == 3


def test_guarded_clip_drops_non_finite_gradients_only():
    w = torch.nn.Parameter(torch.ones(3))
    guard = NonFiniteGuard("ppo", "skip", update="minibatch update", warn=lambda m: None)
    clip = guarded_clip_grad_norm(guard, where=lambda: "step 7")
    (w * torch.tensor([1.0, 2.0, 2.0])).sum().backward()
    assert clip([w], 1.0) == pytest.approx(3.0) and w.grad is not None
    assert float(w.grad.norm()) == pytest.approx(1.0)  # clipped to max_norm
    w.grad = torch.tensor([math.nan, 0.0, 0.0])
    assert math.isnan(clip([w], 1.0)) and w.grad is None and guard.skipped == 1


def test_check_finite_parameters_names_the_tensor():
    check_finite_parameters([("a", torch.ones(2)), ("steps", torch.tensor([1]))], "control", "env step 8")
    with pytest.raises(NonFiniteError, match=r"^control: parameter b is non-finite at env step 8; checkpoint not"):
        check_finite_parameters([("a", torch.ones(2)), ("b", torch.tensor([1.0, math.inf]))], "control", "env step 8")


def test_check_finite_parameters_is_exact_whatever_the_sum():
    big = torch.full((4,), 3e38)  # finite weights whose sum overflows to inf: not an error
    check_finite_parameters([("big", big), ("neg", -big)], "sft", "step 1")
    for bad in (torch.tensor([1.0, math.nan]), torch.tensor([-math.inf, 1.0]), torch.tensor([math.inf, -math.inf])):
        with pytest.raises(NonFiniteError, match="parameter w is non-finite"):
            check_finite_parameters([("w", bad)], "sft", "step 1")


def test_manifest_checksum_is_xxh3_and_earlier_sha256_manifests_still_verify(tmp_path):
    import hashlib
    import json

    import xxhash

    from rl_core.infra.runs import manifest_problem, write_manifest

    d = tmp_path / "ckpt"
    d.mkdir()
    (d / "w.bin").write_bytes(b"weights" * 1000)
    write_manifest(d / MANIFEST_FILE)
    entry = json.loads((d / MANIFEST_FILE).read_text())["files"]["w.bin"]
    assert entry == {"size": 7000, "xxh3_128": xxhash.xxh3_128(b"weights" * 1000).hexdigest()}
    assert manifest_problem(d / MANIFEST_FILE) is None
    # a manifest of the earlier format (sha256) verifies the same files, and catches a changed byte
    (d / MANIFEST_FILE).write_text(json.dumps({"format": "rlhf.manifest/1", "files": {
        "w.bin": {"size": 7000, "sha256": hashlib.sha256(b"weights" * 1000).hexdigest()}}}))
    assert manifest_problem(d / MANIFEST_FILE) is None
    (d / "w.bin").write_bytes(b"Weights" + b"weights" * 999)
    assert manifest_problem(d / MANIFEST_FILE) == "w.bin does not match its checksum"


def test_inputs_recorded_with_sha256_by_an_earlier_version_still_compare(tmp_path):
    import dataclasses
    import hashlib

    from rl_core.infra.runs import input_fingerprints, inputs_change

    f = tmp_path / "train.jsonl"
    f.write_text('{"text": "a"}\n')
    cfg = dataclasses.make_dataclass("Cfg", [("output_dir", str)])(str(tmp_path / "out"))
    now = input_fingerprints(cfg, {"train_data": f})
    assert set(now["train_data"]["files"]["train.jsonl"]) == {"size", "xxh3_128"}
    old = {"train_data": {"path": str(f), "files": {"train.jsonl": {
        "size": f.stat().st_size, "sha256": hashlib.sha256(f.read_bytes()).hexdigest()}}}}
    assert inputs_change(old, now) is None
    f.write_text('{"text": "b"}\n')  # same size, other bytes
    assert inputs_change(old, input_fingerprints(cfg, {"train_data": f})) == \
        f"train_data: {f} changed (same size, different content)"


@pytest.mark.parametrize("max_norm", [math.inf, 1e6, 0.05])
def test_clip_grad_norm_is_torchs_bit_for_bit(max_norm):
    """rl_core's clip_grad_norm_ against torch.nn.utils.clip_grad_norm_ on the same gradients: the same norm
    and the same clipped gradients, to the bit (unclipped, barely clipped and clipped)."""
    torch.manual_seed(0)
    params = [torch.nn.Parameter(torch.randn(s)) for s in ((64, 4), (64,), (1, 64), (1,))]
    grads = [torch.randn_like(p) for p in params]
    twins = [torch.nn.Parameter(p.detach().clone()) for p in params]
    for p, q, g in zip(params, twins, grads):
        p.grad, q.grad = g.clone(), g.clone()
    twins[2].grad = None  # a parameter without a gradient is passed over by both
    params[2].grad = None
    ours = clip_grad_norm_(params, max_norm)
    theirs = torch.nn.utils.clip_grad_norm_(twins, max_norm)
    assert torch.equal(ours, theirs)
    for p, q in zip(params, twins):
        assert (p.grad is None and q.grad is None) or torch.equal(p.grad, q.grad)
    assert float(clip_grad_norm_([torch.nn.Parameter(torch.ones(2))], 1.0)) == 0.0  # no gradients: norm 0
