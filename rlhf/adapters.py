"""LoRA adapters through ``peft``: the config section, wrapping, the adapter-disabled reference, loading, merging.

LoRA (Hu et al. 2022, eq. 3) trains a low-rank update ``W + (alpha / r) * B A`` of each targeted linear layer
and freezes ``W``, so a policy's trainable state is a few MB and -- the point for RLHF -- the frozen reference
model IS the base: the same module with the adapter switched off (``with model.disable_adapter():``), not a
second copy of the weights (TRL does the same in its DPO/PPO/GRPO trainers).

- :class:`PeftConfig`: the ``peft`` section every training stage carries (``--peft.enabled true --peft.r 16``).
- :func:`wrap`: a model -> a ``peft.PeftModel`` (``task_type`` ``CAUSAL_LM``, or ``SEQ_CLS`` for reward models
  and critics, whose new ``score`` head is trained in full and saved with the adapter).
- :func:`adapter_disabled`: the reference forward (a no-op context for a model without an adapter).
- :func:`is_adapter_dir`, :func:`adapter_base`: an adapter directory is recognised by ``adapter_config.json``;
  its base is ``base_model_name_or_path`` (saved as an absolute path).
- :func:`load_causal_lm_any`, :func:`load_reward_model_any`: a plain model directory or an adapter directory in,
  the model out (the adapter applied to its base, trainable or not).
- :func:`merge_to_dir`: an adapter directory -> a plain merged Hugging Face directory (``rlhf merge``).
- :func:`parameter_report`: trainable / total parameters and the weights' memory, printed at each stage's start.

Adapters are saved in PEFT's own format (``adapter_config.json``, ``adapter_model.safetensors``) beside the
tokenizer; when the tokenizer grew (a pad token was added) PEFT also saves the resized embedding rows, so the
directory reloads to exactly the trained model.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from rl_core.infra.config import UserError, check, check_positive, option
from rlhf.models import (ADAPTER_CONFIG, adapter_base, adapter_task, count_parameters, is_adapter_dir,
                         load_causal_lm, load_reward_model, load_tokenizer, save_model)

TaskType = Literal["CAUSAL_LM", "SEQ_CLS"]
BASE_MODEL_DIR = "base_model"  # a LoRA stage started from an adapter dir: the merged start, the new adapter's base


@dataclass
class PeftConfig:
    """``peft``: train a LoRA adapter instead of every weight (Hu et al. 2022)."""

    enabled: bool = option(False, "train a LoRA adapter (peft) instead of every weight")
    r: int = option(16, "LoRA rank")
    alpha: float = option(32.0, "LoRA alpha: the update is scaled by alpha / r")
    dropout: float = option(0.0, "dropout on the LoRA input (0 keeps --resume bit-exact and policy == reference "
                            "at step 0)")
    target_modules: list[str] = option(["all-linear"], "module names (or suffixes) to adapt; all-linear = every "
                                       "linear layer but the output head")
    modules_to_save: list[str] = option([], "modules trained in full and saved with the adapter (reward models "
                                        "and critics add their score head themselves)")
    bias: Literal["none", "all", "lora_only"] = option("none", "which biases are trained")
    base_dtype: Literal["auto", "fp32", "bf16"] = option(
        "auto", "dtype the frozen base weights of the adapted linear layers are kept in; auto: bf16 under "
        "--precision bf16 (whose autocast casts them to bf16 for every matmul anyway: the same products, half "
        "their memory, no per-step cast; not under FSDP / DeepSpeed, which shard one dtype), else fp32")

    def __post_init__(self) -> None:
        check_positive(self, "r", "alpha")
        check(0.0 <= self.dropout < 1.0, f"peft.dropout must be in [0, 1), got {self.dropout!r}")
        check(bool(self.target_modules), "peft.target_modules must name at least one module (or all-linear)")

    def lora_config(self, task_type: TaskType = "CAUSAL_LM") -> Any:
        """The ``peft.LoraConfig`` of this section."""
        from peft import LoraConfig

        targets: Any = "all-linear" if list(self.target_modules) == ["all-linear"] else list(self.target_modules)
        return LoraConfig(r=self.r, lora_alpha=self.alpha, lora_dropout=self.dropout, target_modules=targets,
                          modules_to_save=list(self.modules_to_save) or None, bias=self.bias, task_type=task_type)


# ----------------------------------------------------------------------------- wrapping
def is_peft_model(model: Any) -> bool:
    from peft import PeftModel

    return isinstance(model, PeftModel)


def wrap(model: Any, cfg: PeftConfig, task_type: TaskType = "CAUSAL_LM") -> Any:
    """``model`` with a fresh LoRA adapter (``peft.get_peft_model``); only the adapter (and, for ``SEQ_CLS``,
    the score head) is trainable. A model that already carries an adapter (an adapter directory loaded
    trainable) is returned as it is: training continues that adapter."""
    from peft import get_peft_model

    if is_peft_model(model):
        return model
    try:
        return get_peft_model(model, cfg.lora_config(task_type))
    except ValueError as e:  # e.g. target_modules that match nothing in this architecture
        raise UserError(f"peft: {str(e).splitlines()[0]}") from None


@contextlib.contextmanager
def adapter_disabled(model: Any) -> Iterator[None]:
    """The base model's forward: ``model.disable_adapter()`` for a PEFT model, nothing otherwise.

    This is how the reference of DPO and PPO (and PPO's frozen starting point) costs no second copy."""
    if is_peft_model(model):
        with model.disable_adapter():
            yield
    else:
        yield


class AdapterDisabled:
    """The base of a PEFT model as a callable model of its own: ``ref(**batch)`` runs ``model`` with its adapter
    switched off and without gradients. The frozen reference of DPO and PPO at no memory cost. It holds no
    parameters of its own (``.eval()`` or ``.requires_grad_(False)`` on it must not reach the trained policy)."""

    def __init__(self, model: Any):
        self.model = model

    @contextlib.contextmanager
    def active(self) -> Iterator[None]:
        """The context every call of the reference runs in: no gradients, the adapter switched off (also entered
        by :mod:`rlhf.fast_forward`, which runs the peft model's weights without calling it)."""
        import torch

        with torch.no_grad(), adapter_disabled(self.model):
            yield

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        with self.active():
            return self.model(*args, **kwargs)

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        return self(*args, **kwargs)

    def eval(self) -> "AdapterDisabled":
        return self

    def requires_grad_(self, flag: bool = False) -> "AdapterDisabled":
        return self

    def to(self, *args: Any, **kwargs: Any) -> "AdapterDisabled":
        return self

    @property
    def config(self) -> Any:
        return self.model.config

    @property
    def device(self) -> Any:
        return next(self.model.parameters()).device

    def parameters(self) -> Any:  # for `next(ref.parameters()).device`; never trained through this object
        return self.model.parameters()


def base_dtype(cfg: PeftConfig, precision: str, sharded: bool) -> Any:
    """The torch dtype a LoRA model's frozen adapted weights are kept in (``cfg.base_dtype``), or None to leave
    them as loaded. ``auto`` is bf16 only where every use of them is a bf16 autocast matmul (``--precision
    bf16``: the engine runs each forward under ``accelerator.autocast()`` and the prepared model's forward is
    autocast's) and no sharding needs one dtype per module (FSDP2 all-gathers a module's parameters as one)."""
    import torch

    if not cfg.enabled or cfg.base_dtype == "fp32" or (cfg.base_dtype == "auto" and (precision != "bf16" or sharded)):
        return None
    return torch.bfloat16


def store_base_weights(model: Any, dtype: Any) -> int:
    """Keep the frozen ``base_layer`` weights of ``model``'s LoRA linear layers in ``dtype``; returns the bytes
    freed. Only those: the embeddings, norms, heads and biases stay as they are (an embedding lookup or a norm
    is not autocast, so a bf16 copy there would change the numbers), and so do the adapters (trained in fp32).
    Under bf16 autocast a matmul casts an fp32 weight to bf16 first, so keeping it in bf16 gives the same
    products: what changes is memory (108M-parameter Llama: 0.4 GB of fp32 base weights to 0.2 GB) and the
    cast each forward did (a copy of every frozen weight per step)."""
    freed = 0
    for module in model.modules():
        base = getattr(module, "base_layer", None)
        if base is None or not hasattr(module, "lora_A") or not hasattr(base, "weight"):
            continue
        w = base.weight
        if w.requires_grad or w.dtype == dtype or not w.is_floating_point():
            continue
        freed += w.numel() * (w.element_size() - dtype.itemsize)
        w.data = w.data.to(dtype)
    return freed


def prepare_for_training(model: Any, cfg: PeftConfig, *, gradient_checkpointing: bool = False,
                         task_type: TaskType = "CAUSAL_LM", base_dtype: Any = None) -> Any:
    """The model a stage trains: with activation (gradient) checkpointing when asked (non-reentrant, so the
    frozen embeddings of a LoRA model need no input gradients; the KV cache off, which training never uses),
    then wrapped with a fresh LoRA adapter when ``cfg.enabled``, its frozen adapted weights kept in
    ``base_dtype`` when given (:func:`base_dtype`, :func:`store_base_weights`)."""
    if gradient_checkpointing:
        inner = model.get_base_model() if is_peft_model(model) else model
        if not getattr(inner, "supports_gradient_checkpointing", False):
            raise UserError(f"gradient_checkpointing: {type(inner).__name__} does not support it")
        enable = getattr(inner, "activation_checkpointing_enable", None)  # transformers 5's name (4's is deprecated)
        if enable is not None:
            enable(activation_checkpointing_kwargs={"use_reentrant": False})
        else:
            inner.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        inner.config.use_cache = False
    if not cfg.enabled:
        return model
    model = wrap(model, cfg, task_type)
    if base_dtype is not None:
        store_base_weights(model, base_dtype)
    return model


@contextlib.contextmanager
def checkpointing_mode(model: Any, enabled: bool) -> Iterator[None]:
    """Train mode inside the block when ``enabled``, for a model that otherwise runs in eval mode (PPO: rollout,
    old and new log-probs from one function). transformers checkpoints a layer only when ``module.training``, so
    an eval-mode update would store every activation; the caller has set every dropout to p = 0
    (:func:`rlhf.models.disable_dropout`, as TRL's ``disable_dropout_in_model`` before its PPO ``model.train()``),
    so train mode computes the same function. The model's modes are restored afterwards."""
    if not enabled:
        yield
        return
    modes = [(m, m.training) for m in model.modules()]
    model.train()
    try:
        yield
    finally:
        for m, mode in modes:
            m.training = mode


def starting_model(model: Any, name: str, cfg: PeftConfig, save_dir: str | Path, tokenizer: Any, *,
                   write: bool = True) -> Any:
    """Record where a LoRA stage's base lives, so its adapter directory names a base that reloads anywhere.

    ``model`` is what :func:`rlhf.models.load_causal_lm` / ``load_reward_model`` returned for ``name`` (the
    stage's ``--model``). A local directory is recorded as an absolute path. An adapter directory came back
    merged into its base; with LoRA on, a fresh adapter goes on top of that merged model, so it is written to
    ``save_dir`` (a plain HF directory) and becomes the new adapter's base; the reference (adapter off) is then
    exactly the starting model. ``write`` is False on all but the main process."""
    if not cfg.enabled:
        return model
    path = None
    if is_adapter_dir(name):
        if write:
            save_model(model, tokenizer, save_dir)
        path = str(Path(save_dir).resolve())
    elif Path(str(name)).expanduser().is_dir():
        path = str(Path(str(name)).expanduser().resolve())
    if path is not None:
        model.name_or_path = path
        model.config._name_or_path = path
    return model


# ----------------------------------------------------------------------------- adapter directories
def _apply_adapter(base_model: Any, path: str | Path, trainable: bool) -> Any:
    from peft import PeftModel

    try:
        return PeftModel.from_pretrained(base_model, str(path), is_trainable=trainable)
    except (OSError, ValueError, RuntimeError, KeyError) as e:
        raise UserError(f"adapter {path}: could not be applied to its base ({str(e).splitlines()[0]})") from None


def load_causal_lm_any(name: str, tokenizer: Any | None = None, *, dtype: Any = None, trainable: bool = False) -> Any:
    """A causal LM from a plain model directory / hub id, or from an adapter directory (base + adapter).

    The tokenizer should be the adapter directory's own (it is saved there), so a pad token added in
    training exists again and the embeddings are resized before the saved rows are loaded."""
    if not is_adapter_dir(name):
        return load_causal_lm(name, tokenizer, dtype=dtype)
    base = load_causal_lm(adapter_base(name), tokenizer, dtype=dtype)
    return _apply_adapter(base, name, trainable)


def load_reward_model_any(name: str, tokenizer: Any | None = None, *, dtype: Any = None,
                          trainable: bool = False) -> Any:
    """A reward model (sequence classification, one label) from a plain directory or an adapter directory."""
    if not is_adapter_dir(name):
        return load_reward_model(name, tokenizer, dtype=dtype)
    base = load_reward_model(adapter_base(name), tokenizer, dtype=dtype)
    return _apply_adapter(base, name, trainable)


def save_adapter(model: Any, tokenizer: Any, out_dir: str | Path) -> Path:
    """Write a PEFT adapter directory (adapter config and weights) with the tokenizer beside it."""
    return save_model(model, tokenizer, out_dir)


def merge(model: Any) -> Any:
    """The plain model with the adapter folded into its weights (``merge_and_unload``)."""
    return model.merge_and_unload() if is_peft_model(model) else model


def merge_to_dir(adapter_dir: str | Path, out_dir: str | Path, *, kind: Literal["auto", "causal_lm", "reward"] = "auto"
                 ) -> Path:
    """Merge the adapter of ``adapter_dir`` into its base and save a plain Hugging Face directory."""
    if not is_adapter_dir(adapter_dir):
        raise UserError(f"{adapter_dir}: not an adapter directory (no {ADAPTER_CONFIG})")
    if kind == "auto":
        kind = "reward" if adapter_task(adapter_dir) == "SEQ_CLS" else "causal_lm"
    tokenizer = load_tokenizer(str(adapter_dir), padding_side="right")
    load = load_reward_model_any if kind == "reward" else load_causal_lm_any
    model = merge(load(str(adapter_dir), tokenizer))
    return save_model(model, tokenizer, out_dir)


# ----------------------------------------------------------------------------- reporting
def parameter_report(model: Any, label: str = "model") -> str:
    """``label: T trainable of N parameters (P%), weights M MB (dtype)`` for the start-of-stage print."""
    params = {id(p): p for p in model.parameters()}.values()
    trainable = sum(p.numel() for p in params if p.requires_grad)
    total = count_parameters(model)
    nbytes = sum(p.numel() * p.element_size() for p in params) + sum(
        b.numel() * b.element_size() for b in model.buffers())
    dtypes = sorted({str(p.dtype).replace("torch.", "") for p in params})
    return (f"{label}: {trainable:,} trainable of {total:,} parameters ({100 * trainable / max(total, 1):.2f}%), "
            f"weights {nbytes / 2**20:.1f} MiB ({', '.join(dtypes)})")
