"""Loading, building and saving language models: a hub id or a local directory in, a plain HF directory out.

Every model this project trains is saved as an ordinary Hugging Face directory (safetensors weights,
``config.json``, ``generation_config.json`` with the pad/eos/bos ids, the tokenizer), so plain
``transformers`` (and TRL) load it with ``AutoModelForCausalLM.from_pretrained(dir)``.

- :func:`resolve_model_source` turns ``--model`` (a local directory or a hub id) into something
  ``from_pretrained`` can open, failing fast with a :class:`UserError` on a missing path or an unreachable
  hub id (no long network hang: offline mode, the local cache and a short probe are tried in that order).
- :func:`load_tokenizer` guarantees a pad token distinct from EOS (padding with EOS makes the model unlearn
  stopping: the collator's masks could not tell a real EOS from padding); the padding side is set
  explicitly by the caller (right for training, left for generation).
- :func:`load_causal_lm` loads the weights and resizes the embeddings when the tokenizer grew.
- :func:`build_tiny_lm` builds a small random Llama or GPT-2 for the embedded task's base model.
- :func:`save_model` writes the plain HF directory.

New model kinds (reward models as ``AutoModelForSequenceClassification(num_labels=1)``, value heads) are
added as further ``load_*`` functions that reuse :func:`resolve_model_source` and :func:`load_tokenizer`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

from rl_core.infra.checkpoint import io_errors, io_reason
from rl_core.infra.config import UserError
from rlhf.chat import stop_token_ids

PAD_TOKEN = "<pad>"
ADAPTER_CONFIG = "adapter_config.json"
PaddingSide = Literal["left", "right"]


# ----------------------------------------------------------------------------- where a model lives
def _looks_like_path(name: str) -> bool:
    """A hub id is ``name`` or ``owner/name``; anything else (``./x``, ``/x``, ``a/b/c``, ``~``) is a path."""
    return (name.startswith((".", "/", "~")) or name.count("/") > 1 or os.sep != "/" and os.sep in name)


def resolve_model_source(name: str, *, probe_timeout: float = 5.0, need: str = "config.json") -> tuple[str, bool]:
    """``(path_or_id, local_files_only)`` for ``from_pretrained``, or a UserError saying why not.

    Order: an existing local directory; a path-like name that does not exist (error); a hub id that is
    in the local cache (used offline); offline mode (``HF_HUB_OFFLINE=1``: error, nothing cached); a
    short probe of the hub (``probe_timeout`` seconds) so an unreachable hub fails in seconds, not after
    the client's retries. ``need`` is the file a local directory must hold (``config.json`` for a model;
    tokenizers pass ``tokenizer_config.json``).
    """
    if not isinstance(name, str) or not name.strip():
        raise UserError("model: expected a local directory or a hub id, got an empty value")
    p = Path(name).expanduser()
    if p.exists():
        if not p.is_dir():
            raise UserError(f"model {name}: not a directory (expected a Hugging Face model directory)")
        if not (p / need).is_file():
            raise UserError(f"{name}: no {need} in this directory (is it a saved model or tokenizer?)")
        return str(p), True
    if _looks_like_path(name):
        raise UserError(f"model {name}: no such directory")
    from huggingface_hub import constants, try_to_load_from_cache

    cached = try_to_load_from_cache(name, need)
    if isinstance(cached, str):
        return name, True
    if constants.HF_HUB_OFFLINE:
        raise UserError(f"model {name}: not a local directory, and not in the hub cache "
                        "(HF_HUB_OFFLINE=1, so the hub is not contacted)")
    from huggingface_hub import HfApi

    try:
        HfApi().model_info(name, timeout=probe_timeout)
    except Exception as e:  # network error, 404, gated repo: all are the user's to fix
        raise UserError(f"model {name}: not a local directory, and the hub could not provide it "
                        f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'no detail'})") from None
    return name, False


# ----------------------------------------------------------------------------- tokenizers
def load_tokenizer(name: str, *, padding_side: PaddingSide = "right") -> Any:
    """AutoTokenizer with a pad token distinct from EOS and an explicit padding side.

    When the tokenizer has no pad token, or its pad token is the EOS token, ``"<pad>"`` is added as a new
    special token; the model's embeddings must then be resized (:func:`load_causal_lm` does it).
    """
    from transformers import AutoTokenizer

    source, local_only = resolve_model_source(name, need="tokenizer_config.json")
    try:
        tok = AutoTokenizer.from_pretrained(source, local_files_only=local_only)
    except (OSError, ValueError) as e:
        raise UserError(f"tokenizer {name}: could not be loaded ({str(e).splitlines()[0]})") from None
    ensure_pad_token(tok)
    tok.padding_side = padding_side
    return tok


def ensure_pad_token(tokenizer: Any) -> bool:
    """Give ``tokenizer`` a pad token distinct from EOS; True when one was added (resize embeddings)."""
    if tokenizer.eos_token_id is None:
        raise UserError("tokenizer has no EOS token; completions could never end")
    if tokenizer.pad_token_id is not None and tokenizer.pad_token_id != tokenizer.eos_token_id:
        return False
    before = len(tokenizer)
    tokenizer.add_special_tokens({"pad_token": PAD_TOKEN})
    return len(tokenizer) != before


@contextlib.contextmanager
def quiet_progress(enabled: bool) -> Iterator[None]:
    """With ``enabled``, silence transformers' per-model progress bars: "Loading weights" (callers enable it for a
    LOCAL directory only: a hub download keeps its bars, they report a real wait) and "Writing model shards".

    A pipeline or an evaluation loads a dozen small local models and saves as many, and a bar for each buries
    the command's own progress display (the demo's log had 15 "Writing model shards" bars, each for one shard
    written in milliseconds). transformers' global setting is restored on exit."""
    from transformers.utils import logging as hf_logging

    was_enabled = hf_logging.is_progress_bar_enabled()
    if enabled and was_enabled:
        hf_logging.disable_progress_bar()
    try:
        yield
    finally:
        if enabled and was_enabled:
            hf_logging.enable_progress_bar()


# ----------------------------------------------------------------------------- frozen models' dtype
FrozenDtype = Literal["fp32", "bf16", "fp16"]
FROZEN_DTYPE_HELP = ("dtype the frozen models are loaded in (the reference; ppo's reward model): bf16/fp16 halve "
                     "their weights' memory, but their log-probs are less exact (bf16 keeps ~3 significant digits, "
                     "so KL and DPO margins carry that noise); with LoRA the reference is the policy's base, "
                     "adapter off, and this does not apply to it")


def frozen_dtype(name: FrozenDtype) -> Any:
    """The torch dtype of a ``ref_dtype`` setting (``fp32``, ``bf16``, ``fp16``)."""
    import torch

    return {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}[name]


def load_frozen_lm(name: str, tokenizer: Any, dtype: FrozenDtype, device: Any) -> Any:
    """A frozen causal LM (a reference): no gradients, eval mode, in ``dtype`` (a ``ref_dtype`` setting), on
    ``device``."""
    return load_causal_lm(name, tokenizer, dtype=frozen_dtype(dtype)).requires_grad_(False).eval().to(device)


# ----------------------------------------------------------------------------- input length
def model_max_length(model: Any, tokenizer: Any) -> int:
    """The longest input the model takes: its position table, capped by the tokenizer's ``model_max_length``."""
    cfg = model.config.get_text_config() if hasattr(model.config, "get_text_config") else model.config
    limits = [getattr(cfg, k, None) for k in ("max_position_embeddings", "n_positions")]
    tok_max = getattr(tokenizer, "model_max_length", None)
    if isinstance(tok_max, int) and 0 < tok_max < 1_000_000:  # HF uses ~1e30 for "unset"
        limits.append(tok_max)
    found = [int(x) for x in limits if isinstance(x, int) and x > 0]
    return min(found) if found else 2048


def fit_max_length(cfg: Any, model: Any, tokenizer: Any) -> Any:
    """``cfg`` with ``max_length`` lowered to the model's positions (:func:`model_max_length`) when it is longer,
    with one warning: a training sequence beyond the position table is an IndexError deep inside the model, so the
    data are cut to what the model takes (the data set's note then says how many examples were cut)."""
    limit = model_max_length(model, tokenizer)
    if cfg.max_length <= limit:
        return cfg
    print(f"warning: max_length {cfg.max_length} is longer than the model's {limit} positions: training sequences "
          f"are cut to {limit} tokens (truncation: {cfg.truncation})", file=sys.stderr, flush=True)
    return dataclasses.replace(cfg, max_length=limit)


# ----------------------------------------------------------------------------- causal LMs
def load_causal_lm(name: str, tokenizer: Any | None = None, *, dtype: Any = None) -> Any:
    """AutoModelForCausalLM from a local directory or hub id, matched to ``tokenizer``.

    Embeddings are resized when the tokenizer has more tokens than the model (e.g. a pad token was
    added), and the config/generation config get the tokenizer's pad/eos/bos ids.
    """
    import torch
    from transformers import AutoModelForCausalLM

    if is_adapter_dir(name):  # a LoRA adapter directory: its base with the adapter merged in
        return _merged_adapter(name, load_causal_lm(adapter_base(name), tokenizer, dtype=dtype))
    source, local_only = resolve_model_source(name)
    try:
        with quiet_progress(local_only):
            model = AutoModelForCausalLM.from_pretrained(source, local_files_only=local_only,
                                                         dtype=dtype or torch.float32)
    except load_errors() as e:
        raise load_failure(name, "a causal LM", e) from None
    if tokenizer is not None:
        match_tokenizer(model, tokenizer)
    return model


def is_adapter_dir(path: str | Path) -> bool:
    """True for a PEFT adapter directory (``adapter_config.json`` beside the adapter weights)."""
    return Path(str(path)).expanduser().joinpath(ADAPTER_CONFIG).is_file()


def _adapter_config(path: str | Path) -> dict[str, Any]:
    import json

    file = Path(str(path)).expanduser() / ADAPTER_CONFIG
    try:
        return json.loads(file.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UserError(f"{file}: not a readable adapter config ({e})") from None


def adapter_base(path: str | Path) -> str:
    """The base model an adapter directory was trained on (its ``base_model_name_or_path``)."""
    base = _adapter_config(path).get("base_model_name_or_path")
    if not base:
        raise UserError(f"{path}: the adapter names no base_model_name_or_path; cannot tell which model it adapts")
    return str(base)


def adapter_task(path: str | Path) -> str | None:
    """The PEFT task type of an adapter directory (``CAUSAL_LM``, ``SEQ_CLS``, ...)."""
    return _adapter_config(path).get("task_type")


def _merged_adapter(path: str, base: Any) -> Any:
    """``base`` with the adapter of ``path`` applied and merged into its weights (a plain model again)."""
    from peft import PeftModel

    try:
        return PeftModel.from_pretrained(base, str(path)).merge_and_unload()
    except (OSError, ValueError, RuntimeError, KeyError) as e:
        raise UserError(f"adapter {path}: could not be applied to its base ({str(e).splitlines()[0]})") from None


def match_tokenizer(model: Any, tokenizer: Any) -> None:
    """Resize embeddings to cover the tokenizer and record its special-token ids in the configs."""
    if len(tokenizer) > model.get_input_embeddings().weight.shape[0]:
        # mean_resizing: new rows start at the mean embedding, not at random (HF's default, kept explicit)
        model.resize_token_embeddings(len(tokenizer), mean_resizing=True)
    for cfg in (model.config, getattr(model, "generation_config", None)):
        if cfg is None:
            continue
        cfg.pad_token_id = tokenizer.pad_token_id
        cfg.eos_token_id = tokenizer.eos_token_id
        if tokenizer.bos_token_id is not None:
            cfg.bos_token_id = tokenizer.bos_token_id
    gen = getattr(model, "generation_config", None)
    stops = stop_token_ids(tokenizer)
    if gen is not None and len(stops) > 1:
        gen.eos_token_id = stops  # EOS and the chat template's end of turn: generate() stops on either (as TRL)


def build_tiny_lm(tokenizer: Any, arch: Literal["llama", "gpt2"] = "llama", *, hidden_size: int = 128,
                  num_layers: int = 4, num_heads: int = 4, intermediate_size: int = 512,
                  max_position_embeddings: int = 128, seed: int | None = None) -> Any:
    """A small randomly initialised causal LM sized to ``tokenizer`` (about 1-5M parameters at the defaults
    for a vocabulary of a few thousand words). Dropout is off (tiny models on tiny data need none, and it
    keeps resume bit-exact). Input and output embeddings are tied.
    """
    import torch
    from transformers import AutoModelForCausalLM, GenerationConfig, GPT2Config, LlamaConfig

    if hidden_size % num_heads:
        raise UserError(f"hidden_size {hidden_size} must be divisible by num_heads {num_heads}")
    ids = dict(pad_token_id=tokenizer.pad_token_id, eos_token_id=tokenizer.eos_token_id,
               bos_token_id=tokenizer.bos_token_id if tokenizer.bos_token_id is not None else tokenizer.eos_token_id)
    if arch == "llama":
        config = LlamaConfig(vocab_size=len(tokenizer), hidden_size=hidden_size, intermediate_size=intermediate_size,
                             num_hidden_layers=num_layers, num_attention_heads=num_heads, num_key_value_heads=num_heads,
                             max_position_embeddings=max_position_embeddings, tie_word_embeddings=True,
                             attention_dropout=0.0, **ids)
    elif arch == "gpt2":
        config = GPT2Config(vocab_size=len(tokenizer), n_embd=hidden_size, n_inner=intermediate_size, n_layer=num_layers,
                            n_head=num_heads, n_positions=max_position_embeddings, resid_pdrop=0.0, embd_pdrop=0.0,
                            attn_pdrop=0.0, tie_word_embeddings=True, **ids)
    else:
        raise UserError(f"arch: expected llama or gpt2, got {arch!r}")
    if seed is not None:
        torch.manual_seed(seed)
    model = AutoModelForCausalLM.from_config(config, dtype=torch.float32)
    model.generation_config = GenerationConfig(**ids)
    return model


def disable_dropout(model: Any) -> None:
    """Set every dropout probability of ``model`` to 0 (as TRL does for preference training), so a policy and its
    reference copy give the same log-probs at step 0, and train mode computes what eval mode does."""
    import torch  # heavy import, as everywhere in this module: only when a model is at hand

    for m in model.modules():
        if isinstance(m, torch.nn.Dropout):
            m.p = 0.0
        # attention dropout applied functionally in train mode (Llama, Qwen2, Mistral, Phi, Gemma, GPT-NeoX keep
        # config.attention_dropout as a float on the attention module): no nn.Dropout to find, so zero the float
        for name, value in vars(m).items():
            if "dropout" in name and isinstance(value, float) and value > 0:
                setattr(m, name, 0.0)


def count_parameters(model: Any) -> int:
    """Number of distinct parameters (tied embeddings counted once)."""
    return sum(p.numel() for p in {id(p): p for p in model.parameters()}.values())


# ----------------------------------------------------------------------------- saving
def save_model(model: Any, tokenizer: Any, out_dir: str | Path, state_dict: dict[str, Any] | None = None) -> Path:
    """Write a plain Hugging Face directory: safetensors weights, config, generation config (pad/eos/bos
    ids), tokenizer. Call on the main process only, with the unwrapped model; ``state_dict`` (the gathered
    full weights, ``accelerator.get_state_dict``) when the model is sharded (FSDP, DeepSpeed ZeRO-3)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    match_tokenizer(model, tokenizer)
    gen = getattr(model, "generation_config", None)  # its token ids were set by match_tokenizer
    with quiet_progress(True):
        if hasattr(model, "peft_config"):  # a LoRA model: PEFT writes the adapter (and resized embedding rows)
            import warnings

            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*save_embedding_layers.*")
                model.save_pretrained(out, state_dict=state_dict)
            if gen is not None:
                gen.save_pretrained(out)  # the stop tokens, for generate() on the adapter or the merged model
        else:
            model.save_pretrained(out, state_dict=state_dict)
    tokenizer.save_pretrained(out)
    return out


def save_model_atomic(model: Any, tokenizer: Any, out_dir: str | Path, state_dict: dict[str, Any] | None = None
                      ) -> Path:
    """:func:`save_model` into a temporary directory, then a rename, so a run killed while saving never
    leaves a half-written model directory (e.g. ``models/step-N``) behind."""
    import shutil

    out = Path(out_dir)
    tmp = out.parent / f".tmp-{out.name}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        save_model(model, tokenizer, tmp, state_dict=state_dict)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)  # a full disk leaves no half-written directory behind
        if isinstance(e, io_errors()):
            raise UserError(f"could not save the model {out} ({io_reason(e, out.parent)})") from None
        raise
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    return out


def load_errors() -> tuple[type[BaseException], ...]:
    """What ``from_pretrained`` raises for a model that is missing, damaged or does not fit its config."""
    from safetensors import SafetensorError

    return (OSError, ValueError, RuntimeError, SafetensorError)


def load_failure(name: str, what: str, e: BaseException) -> UserError:
    """The one line for a model that would not load: damaged weights name their file, weights that do not
    fit ``config.json`` say so, anything else gives the loader's first line."""
    first = str(e).splitlines()[0] if str(e) else type(e).__name__
    if type(e).__name__ == "SafetensorError":
        bad = next((f.name for f in sorted(Path(name).glob("*.safetensors")) if _unreadable_safetensors(f)), None)
        return UserError(f"model {name}: {bad or 'a .safetensors file'} is damaged (truncated or corrupted: "
                         f"{first}); save or copy it again")
    if "mismatch" in str(e).lower():
        return UserError(f"model {name}: the weights do not match its config.json (tensor shapes differ: the "
                         "config or the weights were replaced)")
    return UserError(f"model {name}: could not be loaded as {what} ({first})")


def _unreadable_safetensors(path: Path) -> bool:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            for key in f.keys():
                f.get_slice(key)
        return False
    except Exception:  # noqa: BLE001 -- any failure to open it is the answer
        return True


# ----------------------------------------------------------------------------- reward models
def load_reward_model(name: str, tokenizer: Any | None = None, *, dtype: Any = None) -> Any:
    """``AutoModelForSequenceClassification`` with ``num_labels=1`` (a scalar reward model).

    ``name`` is a saved reward model, or a causal-LM directory / hub id to initialise one from (the
    transformer is kept, the LM head dropped and a new linear head ``score`` created; transformers' load
    report about those two expected differences is silenced). The score is read at the last non-pad
    token, so ``config.pad_token_id`` is set from ``tokenizer`` (see :func:`rlhf.reward_model.reward_scores`).
    """
    import logging

    import torch
    from transformers import AutoModelForSequenceClassification

    class HeadSwapReport(logging.Filter):
        """Drops transformers' load report when it only lists the expected head swap (score.* missing,
        lm_head.* unexpected); any other difference is still reported."""

        def filter(self, record: logging.LogRecord) -> bool:
            msg = record.getMessage()
            if "LOAD REPORT" not in msg:
                return True
            keys = [ln.split("|")[0].strip() for ln in msg.splitlines()
                    if "|" in ln and ("MISSING" in ln or "UNEXPECTED" in ln)]
            return not keys or not all(k.startswith(("score.", "lm_head.")) for k in keys)

    if is_adapter_dir(name):
        if adapter_task(name) == "SEQ_CLS":  # a LoRA reward model
            return _merged_adapter(name, load_reward_model(adapter_base(name), tokenizer, dtype=dtype))
        # a causal-LM adapter (a LoRA SFT model): merged, then a reward model initialised from the merged LM
        import tempfile

        tok = tokenizer if tokenizer is not None else load_tokenizer(name)
        with tempfile.TemporaryDirectory(prefix="rlhf-merged-") as tmp:
            save_model(load_causal_lm(name, tok, dtype=dtype), tok, tmp)
            return load_reward_model(tmp, tokenizer, dtype=dtype)
    source, local_only = resolve_model_source(name)
    log = logging.getLogger("transformers.modeling_utils")
    quiet = HeadSwapReport()
    log.addFilter(quiet)
    try:
        with quiet_progress(local_only):
            model = AutoModelForSequenceClassification.from_pretrained(
                source, num_labels=1, local_files_only=local_only, dtype=dtype or torch.float32)
    except (*load_errors(), KeyError) as e:
        raise load_failure(name, "a reward model", e) from None
    finally:
        log.removeFilter(quiet)
    if model.config.num_labels != 1:
        raise UserError(f"model {name}: a reward model needs num_labels=1, this one has {model.config.num_labels}")
    if tokenizer is not None:
        match_tokenizer(model, tokenizer)
    return model
