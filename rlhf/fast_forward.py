"""A lean forward for the Llama family, reading the Hugging Face module's own parameters.

Why: a transformers 5 ``LlamaForCausalLM`` forward does per-call work besides the arithmetic -- building the
attention mask, dispatching the attention interface, the rotary-embedding module, the cache object's bookkeeping,
output dataclasses and kwargs plumbing -- which small models on a CPU cannot amortise. The same math written as a
plain function of the module's weights does only the tensor work: RMSNorm, rotary embeddings (Su et al. 2021,
"RoFormer"), grouped-query attention through ``scaled_dot_product_attention``, the SiLU-gated MLP (Shazeer 2020,
"GLU Variants Improve Transformer") and the LM head at the positions asked for. Where it pays (measured on the
demo's 1.1M-parameter Llama, one thread, a shared machine): a batch-64 decode step with its pre-allocated cache
(about 1.3x); a training forward/backward of 32 x 64 tokens is matrix-product bound and gains little.

It reads the parameters of the very module it is given (``layer.self_attn.q_proj.weight``, ...), so autograd,
optimisers, checkpoints and saving see an ordinary HF model; only the Python around the arithmetic differs.
:func:`lean_plan` decides once per model whether the lean path gives the HF forward's numbers: Llama, Mistral
(no sliding window narrower than the row) and Qwen2 (q/k/v bias, every layer full attention) causal LMs
(:func:`causal_lm_logits`: the LM head) and sequence classifiers (:func:`classifier_scores`: reward models, the
score head only where it is read) with the default RoPE, SDPA or eager attention, no attention dropout while
training, no gradient checkpointing, no hooks or patched ``forward`` (accelerate's mixed-precision wrapper,
offloading) and not inside a DDP / FSDP wrapper (whose forward hooks the gradient sync). A LoRA ``peft`` model
runs too: its base model through the lean path, a LoRA ``Linear`` in its plain state (adapter on or disabled, not
merged, no DoRA) written out as one ``addmm`` (:func:`_lora_linear`: peft's numbers, its dropout, and
``disable_adapter()`` for the DPO/PPO reference, :class:`rlhf.adapters.AdapterDisabled`), every other submodule
that is not a plain ``nn.Linear`` / ``nn.Embedding`` (a merged LoRA layer, a ``modules_to_save`` copy) called
as a module; other peft methods (prompt learning, activated LoRA) change the forward itself and run peft's.
Anything else runs the HF forward.

The sampler's forward (with a :class:`StaticCache`, no gradients) does less besides: the prefill runs the real
prompt tokens only (``packed``: left padding was over half the rows of the demo's prompts), a decode step's
attention is two small matrix products (:func:`_decode_attention`), residual adds are fused into the matmul
(:func:`_add_linear`), a small model's q/k/v and gate/up projections run as one matmul each (:func:`_fused_weights`),
the rotary table is computed once per rollout, and the cache's memory is kept between rollouts. Together with the
sampler's own loop, about 1.2x a batch-64 rollout of the demo's model (benchmarks/README.md, rollout_speed).

Half-precision training on CPU (``--precision bf16``) keeps less for the backward than autograd of the same ops
would: each matmul input is cast once however many layers read it (:func:`_matmul_input`) and attention recomputes
its probabilities in the backward (:class:`_RecomputedAttention`). Training in any precision recomputes the MLP's
SiLU (:class:`_SiluGate`, autograd's exact numbers).
``set_fast_forward("off")`` (``fast_forward: off`` in a training config, or ``RLHF_FAST_FORWARD=off``) turns the
lean path off everywhere.
``tests/rlhf/test_fast_forward.py`` checks logits, log-probs, reward scores, gradients and sampled tokens against
HF's (and peft's: adapter on with dropout, off, merged).

Masks: ``None`` (plain causal), a ``[B, T]`` 0/1 padding mask (keys that are padding are hidden; every query
sees itself, so a padding query's row is never empty -- its output is unused), or a 4-D bool ``[B, 1, Tq, Tk]``
mask used as given (the shared-prompt pair layout of :mod:`rlhf.sequence`).
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import weakref
from collections.abc import Callable
from contextlib import AbstractContextManager as ContextManager
from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = ["LeanPlan", "StaticCache", "lean_plan", "set_fast_forward", "causal_lm_logits", "classifier_scores",
           "lean_hidden", "lean_logits", "lean_usable"]

_FAMILIES = ("Llama", "Mistral", "Qwen2")
# the head each supported class puts on the decoder: the LM head of a causal LM, the score head of a
# sequence-classification model (a reward model)
_HEADS = {f"{family}For{kind}": head for family in _FAMILIES
          for kind, head in (("CausalLM", "lm_head"), ("SequenceClassification", "score"))}
_mode = os.environ.get("RLHF_FAST_FORWARD", "auto")
_plans: "weakref.WeakKeyDictionary[torch.nn.Module, LeanPlan | None]" = weakref.WeakKeyDictionary()
_reported: set[str] = set()
_HALF = (torch.bfloat16, torch.float16)  # the half-precision dtypes (a forward's own, or autocast's)


def set_fast_forward(mode: str) -> None:
    """``"auto"``: the lean forward wherever :func:`lean_plan` supports the model; ``"off"``: the HF forward."""
    global _mode
    if mode not in ("auto", "off"):
        raise ValueError(f"fast_forward must be 'auto' or 'off', got {mode!r}")
    # RLHF_FAST_FORWARD=off wins over a config's default "auto", so the environment can switch it off for any run
    _mode = "off" if os.environ.get("RLHF_FAST_FORWARD") == "off" else mode


@dataclass
class LeanPlan:
    """What the lean forward needs of one model: its modules (read at call time) and its shape constants.

    The model is held by a weak reference: the plan is the value of a weak-keyed cache whose key is the model,
    and a strong reference from the value would keep every model ever planned alive (a 108M-parameter frozen
    reference freed after its pre-pass stayed resident: +0.45 GiB peak RSS in full DPO on the 135M shape)."""

    model_ref: weakref.ref
    outer_ref: weakref.ref  # the model planned: the same as model_ref, or the peft model around it
    types: tuple[type, type]  # (outer, model) classes when planned: FSDP2 swaps a module's class in place
    head: str  # "lm_head" (causal LM) or "score" (sequence classification)
    num_heads: int
    num_kv_heads: int
    head_dim: int
    sliding_window: int | None

    @property
    def model(self) -> torch.nn.Module:
        return self.model_ref()

    @property
    def base(self) -> torch.nn.Module:
        return self.model.model


def _amp_patched(mod: torch.nn.Module) -> bool:
    """Whether ``mod.forward`` is accelerate's native mixed-precision patch: the original forward (kept as
    ``_original_forward``) run under autocast, its outputs cast to float32."""
    return "forward" in vars(mod) and "_original_forward" in vars(mod)


def _other_patch(mod: torch.nn.Module) -> bool:
    """Whether ``mod.forward`` was replaced by anything but accelerate's mixed-precision patch."""
    return "forward" in vars(mod) and not _amp_patched(mod)


def _unsupported_reason(model: torch.nn.Module) -> str | None:
    name = type(model).__name__
    if name not in _HEADS:
        return f"{name} is not a Llama-family causal LM or sequence classifier"
    cfg = model.config
    if getattr(cfg, "_attn_implementation", None) not in ("sdpa", "eager"):
        return f"attention implementation {cfg._attn_implementation!r}"
    rope = getattr(cfg, "rope_parameters", None) or {}
    if rope.get("rope_type", "default") != "default" or getattr(model.model.rotary_emb, "rope_type", "") != "default":
        return f"rope_type {rope.get('rope_type')!r}"
    if any(t != "full_attention" for t in (getattr(cfg, "layer_types", None) or [])):
        return "sliding-window layers"
    if getattr(cfg, "hidden_act", "silu") != "silu":
        return f"hidden_act {cfg.hidden_act!r}"
    if _checkpointing(model):
        return "gradient checkpointing"
    if hasattr(model, "_hf_hook") or any(mod._forward_hooks or mod._forward_pre_hooks for mod in model.modules()):
        return "forward hooks (offloading, a wrapper?)"
    if _other_patch(model):  # (accelerate's mixed-precision patch is decided per call: lean_usable)
        return "a patched forward"
    return None


def _peft_base(model: torch.nn.Module) -> tuple[torch.nn.Module, str | None]:
    """The HF model the lean forward runs for ``model``: ``model`` itself, or a LoRA peft model's base model
    (whose LoRA linears the lean forward calls as modules, as the base model's own forward does). Other peft
    methods change the forward itself (prompt learning prepends virtual tokens, activated LoRA needs per-call
    offsets): the reason they need the peft forward."""
    peft = sys.modules.get("peft")
    if peft is None or not isinstance(model, peft.PeftModel):
        return model, None
    cfg = model.active_peft_config
    if cfg.peft_type != "LORA" or getattr(cfg, "alora_invocation_tokens", None):
        return model, f"peft method {cfg.peft_type}"
    if _other_patch(model) or model._forward_hooks or model._forward_pre_hooks:
        return model, "a patched or hooked peft forward"
    return model.get_base_model(), None


def _checkpointing(model: torch.nn.Module) -> bool:
    flag = getattr(model, "is_activation_checkpointing", None)  # transformers 5's name; 4's is deprecated in 5
    return bool(getattr(model, "is_gradient_checkpointing", False) if flag is None else flag)


def lean_plan(model: torch.nn.Module) -> LeanPlan | None:
    """The lean forward's plan for ``model``, or None when the HF forward must run (decided once per model,
    reported once per reason on stderr). A DDP/FSDP wrapper is never unwrapped: its forward does work (gradient
    sync) that a call on the inner weights would skip. A LoRA peft model is planned on its base model, whose
    LoRA layers the lean forward calls (:func:`_peft_base`)."""
    if _mode == "off":
        return None
    try:
        return _plans[model]
    except (KeyError, TypeError):
        pass
    inner, reason = _peft_base(model)
    reason = reason or _unsupported_reason(inner)
    plan = None
    if reason is None:
        cfg = inner.config
        heads = cfg.num_attention_heads
        plan = LeanPlan(model_ref=weakref.ref(inner), outer_ref=weakref.ref(model), types=(type(model), type(inner)),
                        head=_HEADS[type(inner).__name__], num_heads=heads,
                        num_kv_heads=getattr(cfg, "num_key_value_heads", None) or heads,
                        head_dim=getattr(cfg, "head_dim", None) or cfg.hidden_size // heads,
                        sliding_window=getattr(cfg, "sliding_window", None) if type(inner).__name__.startswith(
                            "Mistral") else None)
    note = f"fast forward: {'lean Llama-family forward' if plan else 'Hugging Face forward'} for " \
           f"{type(inner).__name__}" + (" with LoRA" if inner is not model else "") + (f" ({reason})" if reason else "")
    if note not in _reported:
        _reported.add(note)
        print(note, file=sys.stderr, flush=True)
    try:
        _plans[model] = plan
    except TypeError:
        pass
    return plan


def _autocast_on(device: torch.device) -> bool:
    return device.type in ("cpu", "cuda") and torch.is_autocast_enabled(device.type)


def lean_usable(plan: LeanPlan, width: int) -> bool:
    """Per call: training-mode attention dropout, gradient checkpointing and a Mistral window narrower than the
    row need HF's forward."""
    m = plan.model
    if (m.training and getattr(m.config, "attention_dropout", 0.0)) or _checkpointing(m):
        return False  # (checkpointing may be switched on after the plan was made)
    for mod, planned in zip((plan.outer_ref(), m), plan.types):
        # changed in place after the plan (FSDP2's class swap and hooks, a patched forward): the model's own
        # forward does work the lean path would skip. accelerate's mixed-precision patch is the exception when
        # autocast is already on (the engine runs every loss under accelerator.autocast()): all it adds then is
        # the float32 outputs, which the caller gives (:func:`_lean_call`)
        if type(mod) is not planned or mod._forward_hooks or mod._forward_pre_hooks or _other_patch(mod):
            return False
        if _amp_patched(mod) and not _autocast_on(plan.base.embed_tokens.weight.device):
            return False
    return plan.sliding_window is None or width <= plan.sliding_window


def _rms_norm(x: torch.Tensor, weight: torch.Tensor, eps: float) -> torch.Tensor:
    # HF's LlamaRMSNorm: normalise in float32, cast back, then scale. Written out rather than F.rms_norm: on CPU
    # (torch 2.13) the fused op raised full DPO's peak RSS on the 135M shape (a 30-layer forward + backward:
    # 3319 MiB vs 3241 written out, HF's 3297) and was slower in inference (0.51 vs 0.32 ms at 64 x 40 x 128),
    # at the same training speed
    if x.dtype == torch.float32 and not torch.is_grad_enabled():
        # the same products in the same order (IEEE products commute), with the mean's small temporary updated
        # in place: a rollout's decode step normalises five [B, 1, H] rows, and each op is mostly dispatch
        return x * (x * x).mean(-1, keepdim=True).add_(eps).rsqrt_() * weight
    h = x.float()
    h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + eps)
    return weight * h.to(x.dtype)


def _rotate_half(x: torch.Tensor) -> torch.Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat((-x2, x1), dim=-1)


def _rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """The rotary embedding applied to ``x`` ``[..., heads, D]`` (Su et al. 2021), as HF's ``apply_rotary_pos_emb``."""
    return x * cos + _rotate_half(x) * sin


def _rope_signed(x: torch.Tensor, cos: torch.Tensor, sin_signed: torch.Tensor) -> torch.Tensor:
    """:func:`_rope` with ``sin_signed``: ``sin`` with its first half negated (:meth:`StaticCache.rotary`'s table).
    ``rotate_half(x) * sin`` is then ``roll(x, D / 2) * sin_signed``: the same products (a negation is exact) in
    two ops instead of four (chunk, negation, concatenation, product), 45 against 66 us at the demo's batch-64
    decode step."""
    return (x.roll(x.shape[-1] // 2, -1) * sin_signed).add_(x * cos)


def _linear(x: torch.Tensor, layer: torch.nn.Module, raw: torch.Tensor | None = None) -> torch.Tensor:
    """``layer(x)``. ``x`` may be :func:`_matmul_input`'s cast of ``raw`` (several layers read one input: it is
    cast once, where autocast would cast it per matmul); ``raw`` is what a layer that is not a plain matmul gets
    (a LoRA dropout draws its mask on it, a module we do not write out runs on it, as in HF's forward)."""
    # a plain nn.Linear as a function call (no module-call overhead); a peft LoRA Linear in its plain state as
    # :func:`_lora_linear`; anything else (another peft layer type, a DoRA variant, a merged layer with its
    # adapter off) through its own forward
    raw = x if raw is None else raw
    if type(layer) is torch.nn.Linear:
        return F.linear(x, layer.weight, layer.bias)
    lora = _plain_lora(layer, raw)
    return layer(raw) if lora is None else _lora_linear(x, raw, *lora)


def _matmul_input(x: torch.Tensor) -> torch.Tensor:
    """``x`` in the dtype autocast gives a matmul's operands (itself without autocast): the same values every
    matmul reading it would compute with. Cast once and shared, it is also saved for the backward once (q, k
    and v read one normed input: under autocast each cast and kept its own bf16 copy)."""
    if _autocast_on(x.device):
        return x.to(torch.get_autocast_dtype(x.device.type))
    return x


def _plain_lora(layer: torch.nn.Module, x: torch.Tensor
                ) -> tuple[torch.nn.Linear, list[tuple[torch.nn.Module, torch.Tensor, torch.Tensor, float]]] | None:
    """``(base, [(dropout, A, B, scaling), ...])`` when ``layer`` is a peft LoRA ``Linear`` whose forward is
    ``base(x) + sum_a B_a(A_a(dropout_a(x))) * scaling_a`` over its active adapters (none while adapters are
    disabled): not merged, no variant (DoRA, ...), no LoRA bias, the dtypes peft would not cast between (or
    autocast on, which casts every matmul's operands). None otherwise: the layer's own forward runs."""
    lora_mod = sys.modules.get("peft.tuners.lora.layer")
    if lora_mod is None or type(layer) is not lora_mod.Linear or type(layer.base_layer) is not torch.nn.Linear \
            or layer.merged or getattr(layer, "fan_in_fan_out", False):
        return None
    base = layer.base_layer
    autocast = _autocast_on(x.device)
    if not autocast and base.weight.dtype != x.dtype:
        return None
    if layer.disable_adapters:
        return base, []
    adapters = []
    for name in layer.active_adapters:
        if name not in layer.lora_A.keys():
            continue
        A, B = layer.lora_A[name], layer.lora_B[name]
        if name in layer.lora_variant or B.bias is not None or A.bias is not None or \
                (not autocast and not (A.weight.dtype == B.weight.dtype == x.dtype)):
            return None
        dropout = layer.lora_dropout[name]
        adapters.append((None if type(dropout) is torch.nn.Identity else dropout, A.weight, B.weight,
                         layer.scaling[name]))
    return base, adapters


def _lora_linear(x: torch.Tensor, raw: torch.Tensor, base: torch.nn.Linear,
                 adapters: list[tuple[torch.nn.Module | None, torch.Tensor, torch.Tensor, float]]) -> torch.Tensor:
    """peft's LoRA ``Linear`` forward, ``base(x) + B(A(dropout(x))) * scaling`` (Hu et al. 2022, eq. 3), as
    functions: the update is one ``addmm(base_out, x A^T, B^T, alpha=scaling)`` instead of a matmul, a scale
    and an add, and under autocast ``x`` is cast to its dtype once for the base and the adapter (peft's layer
    casts it per matmul; ``raw`` is the input before that cast, for a dropout). Why: at the 135M shape with LoRA
    on every linear layer, a bf16 step ran 210 layers' worth of these small ops, casts, scales and adds; written
    as one ``addmm`` each its training step took 1.10-1.22 s against 1.39-1.64 s (4 x 128 tokens, 1 thread,
    with ``peft.base_dtype`` bf16). The same values as peft's (to the rounding of one fused add;
    tests/rlhf/test_fast_forward.py)."""
    x = _matmul_input(x)
    out = F.linear(x, base.weight, base.bias)
    for dropout, A, B, scaling in adapters:
        xa = x if dropout is None else _matmul_input(dropout(raw))
        flat = out.reshape(-1, out.shape[-1])
        out = torch.addmm(flat, F.linear(xa, A).reshape(flat.shape[0], -1), B.t(), alpha=scaling).view(out.shape)
    return out


def _explicit_attention(x: torch.Tensor) -> bool:
    """Whether a forward on ``x`` (the embeddings) runs :func:`_attention`'s explicit form: a half-precision
    (dtype or autocast) CPU forward that will be differentiated. Decided once per forward."""
    return x.device.type == "cpu" and torch.is_grad_enabled() and (
        x.dtype in _HALF or (_autocast_on(x.device) and torch.get_autocast_dtype("cpu") in _HALF))


def _attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None, is_causal: bool,
               scale: float, gqa: bool, explicit: bool) -> torch.Tensor:
    """Softmax attention ``[B, H, T, D]``: SDPA, or with ``explicit`` (:func:`_explicit_attention`) the
    explicit form (HF's eager attention: scores, mask, fp32 softmax, values).

    Why: on CPU, SDPA's backward in bf16 is several times slower than the three explicit ops (measured on the
    135M shape, batch 4 x 9 heads x 128 positions: 7.6 ms against 3.0 ms a layer; in fp32 SDPA's is the faster,
    4.0 against 5.4 ms), so under ``--precision bf16`` training paid more for attention's backward than for all
    of a layer's matmuls. Same math: tests/rlhf/test_fast_forward.py compares the two.
    """
    if not explicit:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=is_causal, scale=scale,
                                              enable_gqa=gqa)
    if is_causal:
        T, S = q.shape[-2], k.shape[-2]
        mask = torch.ones(T, S, dtype=torch.bool, device=q.device).tril(S - T)
    # in the matmuls' dtype (under autocast they would cast them to it: the same values), so that what the
    # backward keeps is bf16, not the rotary embedding's float32
    q, k, v = _matmul_input(q), _matmul_input(k), _matmul_input(v)
    if not torch.is_grad_enabled() or not (q.requires_grad or k.requires_grad or v.requires_grad):
        return _explicit_forward(q, k, v, mask, scale)
    return _RecomputedAttention.apply(q, k, v, mask, scale)


def _repeat_kv(t: torch.Tensor, rep: int) -> torch.Tensor:
    """Grouped-query attention's keys or values ``[B, KV, S, D]`` repeated for each query head: ``[B, KV*rep, S, D]``."""
    return t if rep == 1 else t.repeat_interleave(rep, dim=1)


def _attention_probs(q: torch.Tensor, k: torch.Tensor, mask: torch.Tensor | None, scale: float) -> torch.Tensor:
    """HF eager attention's probabilities: ``softmax(q k^T * scale)`` in float32, masked keys at the dtype's
    minimum (so a fully masked row stays finite)."""
    scores = torch.matmul(q, k.transpose(-1, -2)) * scale
    if mask is not None:
        scores = scores.masked_fill(~mask, torch.finfo(scores.dtype).min)
    return torch.softmax(scores, dim=-1, dtype=torch.float32)


def _explicit_forward(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None,
                      scale: float) -> torch.Tensor:
    """The explicit form's output, ``probs @ v``, for ``k``/``v`` with ``KV`` heads (repeated here per query head)."""
    rep = q.shape[1] // k.shape[1]
    return _attention_probs(q, _repeat_kv(k, rep), mask, scale).to(q.dtype) @ _repeat_kv(v, rep)


class _RecomputedAttention(torch.autograd.Function):
    """:func:`_attention_probs` ``(q, k) @ v`` whose backward recomputes the probabilities from ``q`` and ``k``
    instead of keeping them, as FlashAttention does (Dao et al. 2022, sec. 3.1), unblocked.

    Why: autograd of the explicit form keeps the float32 probabilities and their half-precision copy, ``[B, H,
    T, T]`` each, per layer: on the 135M shape's DPO pair rows (4 x 246 tokens, 9 heads, 30 layers) 390 MB of a
    LoRA step's peak, where q, k and v are 60 MB. The recomputation costs one more ``q k^T`` and softmax per
    layer in the backward. The forward is the explicit form's, op for op; the backward is the explicit form's
    gradient (softmax: ``dS = P * (dP - rowsum(dP * P))``), checked against SDPA in tests/rlhf/test_fast_forward.py.
    """

    # (custom_fwd/custom_bwd: the backward runs under the forward's autocast state, as autograd's own ops do; this
    # form runs on CPU only, see _explicit_attention)
    @staticmethod
    @torch.amp.custom_fwd(device_type="cpu")
    def forward(ctx, q, k, v, mask, scale):  # type: ignore[override]
        ctx.save_for_backward(q, k, v, mask)  # k, v: [B, KV, S, D], not repeated per query head
        ctx.scale = scale
        return _explicit_forward(q, k, v, mask, scale)

    @staticmethod
    @torch.amp.custom_bwd(device_type="cpu")
    def backward(ctx, grad_out):  # type: ignore[override]
        q, k, v, mask = ctx.saved_tensors
        B, KV, S, D = k.shape
        rep = q.shape[1] // KV
        k, v = _repeat_kv(k, rep), _repeat_kv(v, rep)
        probs = _attention_probs(q, k, mask, ctx.scale)  # float32 [B, H, T, S]
        grad_v = probs.to(q.dtype).transpose(-1, -2) @ grad_out
        grad_probs = (grad_out @ v.transpose(-1, -2)).float()
        # softmax's gradient, P * (dP - rowsum(dP * P)), by autograd's own kernel. A masked key has P = 0 (its
        # score is the dtype's minimum), so its gradient is 0 without the masked_fill's backward; only a row
        # with no visible key would differ, and this module builds none (every query sees itself)
        grad_scores = torch._softmax_backward_data(grad_probs, probs, -1, torch.float32).to(q.dtype)
        grad_q = (grad_scores @ k) * ctx.scale  # (the scale on the smaller [.., T, D] side)
        grad_k = (grad_scores.transpose(-1, -2) @ q) * ctx.scale
        if rep > 1:  # each key/value head served rep query heads: its gradient is their sum
            grad_k = grad_k.view(B, KV, rep, S, D).sum(2)
            grad_v = grad_v.view(B, KV, rep, S, D).sum(2)
        return grad_q, grad_k, grad_v, None, None


def _silu_gate(gate: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
    """The SiLU-gated MLP's ``silu(gate) * up``; in training, :class:`_SiluGate`, which keeps ``gate`` and
    ``up`` only. Its backward runs autograd's own two kernels on the same inputs, so float32 training gets
    autograd's exact numbers (tests/rlhf/test_fast_forward.py checks equality) with one tensor fewer kept."""
    if torch.is_grad_enabled() and (gate.requires_grad or up.requires_grad):
        return _SiluGate.apply(gate, up)
    if not torch.is_grad_enabled():  # in place: the two are this call's own fresh outputs, and nothing keeps them
        return F.silu(gate, inplace=True).mul_(up)
    return F.silu(gate) * up


class _SiluGate(torch.autograd.Function):
    """``silu(gate) * up`` whose backward recomputes ``silu(gate)`` instead of keeping it.

    Why: autograd of the two ops keeps ``gate`` (for SiLU's gradient), ``silu(gate)`` and ``up`` (for the
    product's): three ``[B, T, intermediate]`` tensors per layer, the largest activations of a Llama layer.
    Recomputing the SiLU (one elementwise op) drops one of them: 86 MB of a LoRA DPO step's saved tensors on the
    135M shape (4 x 246 tokens, 30 layers, bf16), twice that in float32. Gradients: ``d up = g * silu(gate)``,
    ``d gate = silu'(gate) * (g * up)`` (torch's ``silu_backward``, the kernel autograd runs for SiLU)."""

    @staticmethod
    def forward(ctx, gate, up):  # type: ignore[override]
        ctx.save_for_backward(gate, up)
        return F.silu(gate) * up

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        gate, up = ctx.saved_tensors
        # autograd's own kernels for the two ops: the product's gradients, then SiLU's (silu_backward)
        return torch.ops.aten.silu_backward(grad * up, gate), grad * F.silu(gate)


def _embed(ids: torch.Tensor, layer: torch.nn.Module) -> torch.Tensor:
    return F.embedding(ids, layer.weight, layer.padding_idx) if type(layer) is torch.nn.Embedding else layer(ids)


# A rollout's KV store of at most this many bytes stays allocated for the model's next rollout (see StaticCache).
_KEPT_STORE_BYTES = 64 << 20
_stores: "weakref.WeakKeyDictionary[torch.nn.Module, list[torch.Tensor]]" = weakref.WeakKeyDictionary()
# One rollout at a time owns a model's kept store and fused weights; a concurrent one (another thread) makes its own.
_owners: "weakref.WeakKeyDictionary[torch.nn.Module, threading.Lock]" = weakref.WeakKeyDictionary()
_owners_lock = threading.Lock()


class StaticCache:
    """Pre-allocated keys and values ``[B, kv_heads, capacity, head_dim]`` per layer; ``length`` slots filled.
    Decoding writes one slot per step instead of concatenating (no reallocation, no cache-object bookkeeping).

    The keys and values of every layer are views of one flat store, and dropping finished rows
    (:meth:`select_rows`) copies them into a second store of the same size, so a rollout allocates its memory once.
    A small store (at most 64 MiB, the demo's is 4) is kept for the model's next rollout. Why: on a CPU, memory
    freshly taken from the OS is paid for on first touch, page by page; a batch-64 rollout of the demo's model
    allocated about 4 MiB of cache per call (and again at every compaction) and spent some 3,000 page faults on
    it, over a tenth of its time. One cache at a time owns a model's kept store (and its fused weights, see
    :func:`_fused_weights`), from its creation to :meth:`release` (or its garbage collection); a cache made
    meanwhile, by a rollout in another thread, allocates its own."""

    def __init__(self, plan: LeanPlan, capacity: int):
        self.capacity = capacity
        self._plan = plan
        n = len(plan.base.layers)
        # bound at the first write, with the keys' own dtype (bf16 under autocast) and batch size
        self.keys: list[torch.Tensor | None] = [None] * n
        self.values: list[torch.Tensor | None] = [None] * n
        self.length = 0
        self._stores: list[torch.Tensor] = []
        self._side = 0  # which of the two stores holds the current rows
        self._block = 0  # elements per layer's keys (or values) in a store
        self._rotary: tuple[torch.Tensor, torch.Tensor] | None = None
        # the rollout's decode-step attention bias [B * kv_heads, 1, capacity] (see set_padding)
        self.padding: torch.Tensor | None = None
        self._fused: _Fused | None | bool = False  # not yet made
        self._program: list[_DecodeLayer] | None | bool = False  # decode's per-layer weights (not yet looked up)
        model = plan.model
        self._owned: threading.Lock | None = None
        if model is not None:
            with _owners_lock:
                lock = _owners.setdefault(model, threading.Lock())
            self._owned = lock if lock.acquire(blocking=False) else None

    def release(self) -> None:
        """Hand the model's kept store and fused weights to the next rollout (the sampler calls it when done)."""
        if self._owned is not None:
            self._owned, lock = None, self._owned
            lock.release()

    def __del__(self) -> None:
        self.release()

    def _allocate(self, like: torch.Tensor) -> None:
        B, KV, _, D = like.shape
        self._block = B * KV * self.capacity * D
        need = 2 * len(self.keys) * self._block  # keys and values of every layer
        owner = self._plan.model if self._owned is not None else None  # only the owner reads or keeps the store
        kept = _stores.get(owner) if owner is not None else None
        if kept and kept[0].numel() >= need and kept[0].dtype == like.dtype and kept[0].device == like.device:
            self._stores = kept
        else:
            self._stores = [like.new_empty(need) for _ in range(2)]
            if owner is not None:
                if 2 * need * like.element_size() <= _KEPT_STORE_BYTES:
                    _stores[owner] = self._stores
                else:
                    _stores.pop(owner, None)
        self.keys, self.values = self._views(B, KV, D)

    def _views(self, B: int, KV: int, D: int) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Every layer's keys and values for ``B`` rows, as views of the current store (layer i's keys in block
        2i, its values in block 2i + 1)."""
        store, block, shape = self._stores[self._side], self._block, (B, KV, self.capacity, D)
        size = B * KV * self.capacity * D
        blocks = [store[j * block: j * block + size].view(shape) for j in range(2 * len(self.keys))]
        return blocks[0::2], blocks[1::2]

    def write(self, i: int, k: torch.Tensor, v: torch.Tensor, start: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Store layer ``i``'s new keys/values at slots ``start..``; return every filled slot's."""
        if self.keys[i] is None:
            self._allocate(k)
        end = start + k.shape[2]
        self.keys[i][:, :, start:end] = k
        self.values[i][:, :, start:end] = v
        return self.keys[i][:, :, :end], self.values[i][:, :, :end]

    def set_padding(self, mask: torch.Tensor, dtype: torch.dtype) -> None:
        """The rollout's padding mask of every slot, ``[B, capacity]`` (1 = a real token; the slots after the
        prompt are the decoded tokens, real even after a row's end). Decode steps then read their attention
        bias from it, a slice, instead of building it from their mask each step (five small ops, 36 of a
        batch-64 step's ~2,200 us); they ignore the ``attention_mask`` they are given, which must be its prefix."""
        self.padding = _padding_bias(mask.bool(), self._plan.num_kv_heads, dtype)

    def select_rows(self, rows: torch.Tensor) -> None:
        """Keep only ``rows`` of the batch (finished rows dropped): one copy into the other store."""
        if self.padding is not None:
            KV = self._plan.num_kv_heads
            self.padding = self.padding.view(-1, KV, *self.padding.shape[1:])[rows].flatten(0, 1)
        if self.keys[0] is None:
            return
        _, KV, _, D = self.keys[0].shape
        old = self.keys + self.values
        self._side = 1 - self._side
        self.keys, self.values = self._views(rows.numel(), KV, D)
        for a, b in zip(old, self.keys + self.values):
            torch.index_select(a, 0, rows, out=b)

    def fused_weights(self) -> _Fused | None:
        """:func:`_fused_weights` of the model, made at the first call of this rollout (its weights do not change
        while it samples)."""
        if self._fused is False:
            self._fused = _fused_weights(self._plan) if self._owned is not None else None
        return self._fused

    def decode(self, input_ids: torch.Tensor, position_ids: torch.Tensor) -> torch.Tensor | None:
        """One decode step of a rollout (``input_ids``, ``position_ids`` ``[B, 1]``, after the prefill and
        :meth:`set_padding`): the final-norm hidden states ``[B, hidden]``, the new keys and values written at
        slot ``length``; None where this rollout cannot take this path (then :func:`lean_hidden`, which gives the
        same numbers). The path: float32 without gradients or autocast, every layer's q/k/v and gate/up fused
        (:func:`_fused_weights`) and its output projections plain ``nn.Linear``. Why: :func:`lean_hidden`'s
        generality (masks, packing, read rows, LoRA, autocast, module lookups) is Python work at every one of
        its calls; here a layer's weights are looked up once per rollout, and a decode step of the demo's
        2-layer model at batch 1 took 0.75 ms instead of 1.07 (3.05 instead of 3.35 at batch 64)."""
        program = self._decode_program()
        if program is None or torch.is_grad_enabled() or _autocast_on(input_ids.device):
            return None
        plan, base = self._plan, self._plan.base
        H, KV, D = plan.num_heads, plan.num_kv_heads, plan.head_dim
        B = input_ids.shape[0]
        x = _embed(input_ids, base.embed_tokens).view(B, -1)
        cos, sin = self.rotary(base.rotary_emb, position_ids, x.dtype)  # [B, 1, D]: broadcast over heads
        start = self.length
        S = start + 1
        bias = self.padding[:, :, :S]
        for i, layer in enumerate(program):
            qk, v = _fused_qkv(_rms_norm(x, layer.norm, layer.eps), layer.qkv, layer.qkv_bias, H + KV, D, cos, sin,
                               _rope_signed)
            keys, values = self.keys[i], self.values[i]
            keys[:, :, start] = qk[:, H:]
            values[:, :, start] = v.view(B, KV, D)
            o = _decode_attention(qk[:, :H].unsqueeze(2), keys[:, :, :S], values[:, :, :S], bias, layer.scaling)
            x = _addmm(x, o.view(B, H * D), layer.o_proj_t, layer.o_proj_bias)
            gated = _fused_gate(_rms_norm(x, layer.post_norm, layer.post_eps), layer.gate_up)
            x = _addmm(x, gated, layer.down_proj_t, layer.down_proj_bias)
        self.length = S
        return _rms_norm(x, base.norm.weight, base.norm.variance_epsilon)

    def _decode_program(self) -> list[_DecodeLayer] | None:
        """:meth:`decode`'s per-layer weights, looked up at its first call of the rollout (None: the path does not
        apply to this model, or the prefill has not run or :meth:`set_padding` not been called)."""
        if self._program is False:
            if self.padding is None or self.keys[0] is None:
                return None
            fused = self.fused_weights()
            layers = self._plan.base.layers
            plain = all(type(m) is torch.nn.Linear and m.weight.dtype == torch.float32
                        for layer in layers for m in (layer.self_attn.o_proj, layer.mlp.down_proj))
            if fused is None or not plain or self._plan.base.embed_tokens.weight.dtype != torch.float32:
                self._program = None
            else:
                self._program = [
                    _DecodeLayer(layer.input_layernorm.weight, layer.input_layernorm.variance_epsilon, qkv, qkv_bias,
                                 layer.self_attn.o_proj.weight.t(), layer.self_attn.o_proj.bias,
                                 layer.post_attention_layernorm.weight,
                                 layer.post_attention_layernorm.variance_epsilon, gate_up,
                                 layer.mlp.down_proj.weight.t(), layer.mlp.down_proj.bias, layer.self_attn.scaling)
                    for layer, qkv, qkv_bias, gate_up in zip(layers, fused.qkv, fused.qkv_bias, fused.gate_up)]
        return self._program

    def rotary(self, rot: torch.nn.Module, position_ids: torch.Tensor, dtype: torch.dtype
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """``cos, sin_signed`` ``[*position_ids.shape, head_dim]`` of the rotary embedding (for
        :func:`_rope_signed`: ``sin``'s first half negated): rows of a table of every position below
        ``capacity`` (computed once per rollout, each row the value HF's module computes for that position),
        instead of the products, concatenation and cos/sin of a fresh computation every step."""
        if self._rotary is None or self._rotary[0].dtype != dtype:
            positions = torch.arange(self.capacity, device=position_ids.device)
            cos, sin = _rotary_cos_sin(rot, positions, dtype)
            half = sin.shape[-1] // 2
            self._rotary = cos, torch.cat((-sin[..., :half], sin[..., half:]), dim=-1)
        return self._rotary[0][position_ids], self._rotary[1][position_ids]


def _rotary_cos_sin(rot: torch.nn.Module, position_ids: torch.Tensor, dtype: torch.dtype
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """HF's Llama rotary embedding at ``position_ids``: ``cos, sin`` ``[*position_ids.shape, head_dim]``."""
    freqs = position_ids[..., None].float() * rot.inv_freq.to(device=position_ids.device, dtype=torch.float)
    emb = torch.cat((freqs, freqs), dim=-1)
    scale = rot.attention_scaling
    cos = emb.cos() * scale if scale != 1.0 else emb.cos()
    sin = emb.sin() * scale if scale != 1.0 else emb.sin()
    return cos.to(dtype), sin.to(dtype)


# Below this many bytes of q/k/v and gate/up weights, rollouts run each pair of projections as one matmul.
_FUSED_MAX_BYTES = 16 << 20
_fused: "weakref.WeakKeyDictionary[torch.nn.Module, _Fused | None]" = weakref.WeakKeyDictionary()


@dataclass
class _Fused:
    """Each layer's q, k, v projections as one ``[(H + 2 KV) D, hidden]`` weight, and gate and up as one
    ``[2 I, hidden]``: copies of the model's weights, made afresh for each rollout into buffers kept between them."""

    qkv: list[torch.Tensor]
    qkv_bias: list[torch.Tensor | None]
    gate_up: list[torch.Tensor]


@dataclass(frozen=True, slots=True)
class _DecodeLayer:
    """One decoder layer's tensors for :meth:`StaticCache.decode`: its norms, the fused q/k/v and gate/up weights
    of :class:`_Fused`, and its output projections transposed for ``addmm``."""

    norm: torch.Tensor
    eps: float
    qkv: torch.Tensor
    qkv_bias: torch.Tensor | None
    o_proj_t: torch.Tensor
    o_proj_bias: torch.Tensor | None
    post_norm: torch.Tensor
    post_eps: float
    gate_up: torch.Tensor
    down_proj_t: torch.Tensor
    down_proj_bias: torch.Tensor | None
    scaling: float


def _fused_weights(plan: LeanPlan) -> _Fused | None:
    """A small model's fused projections, copied from its current weights, for one rollout (a
    :class:`StaticCache`'s lifetime); None where a layer is not plain ``nn.Linear`` (LoRA, another module) or the
    weights are over ``_FUSED_MAX_BYTES``. Why: a batch-64 decode step of the demo's 2-layer model is over half
    small-op overhead; one matmul for q/k/v (and one rotary embedding for q and k together) and one for gate/up
    instead of five matmuls and two rotaries per layer. A large model's step is its matmuls' arithmetic, and a
    copy of its weights would cost memory. The copy is made per rollout, not on a change of the weights' version
    counters: a fused AdamW step (``fused=True``, our default) updates parameters without bumping them."""
    model = plan.model
    groups = []
    for layer in plan.base.layers:
        a, m = layer.self_attn, layer.mlp
        if any(type(x) is not torch.nn.Linear for x in (a.q_proj, a.k_proj, a.v_proj, m.gate_proj, m.up_proj)) \
                or m.gate_proj.bias is not None or m.up_proj.bias is not None \
                or not ((a.q_proj.bias is None) == (a.k_proj.bias is None) == (a.v_proj.bias is None)):
            return None
        groups.append(((a.q_proj.weight, a.k_proj.weight, a.v_proj.weight),
                       None if a.q_proj.bias is None else (a.q_proj.bias, a.k_proj.bias, a.v_proj.bias),
                       (m.gate_proj.weight, m.up_proj.weight)))
    kept = _fused.get(model, False)
    if kept is None:
        return None
    if kept is False or any(buf.dtype != qkv[0].dtype or buf.device != qkv[0].device
                            for buf, (qkv, _, _) in zip(kept.qkv, groups)):
        size = sum(t.numel() * t.element_size() for qkv, _, gu in groups for t in qkv + gu)
        if size > _FUSED_MAX_BYTES:
            _fused[model] = None
            return None

        def buffer(parts: tuple[torch.Tensor, ...]) -> torch.Tensor:
            return parts[0].new_empty((sum(t.shape[0] for t in parts), *parts[0].shape[1:]))

        kept = _Fused(qkv=[buffer(qkv) for qkv, _, _ in groups],
                      qkv_bias=[None if bias is None else buffer(bias) for _, bias, _ in groups],
                      gate_up=[buffer(gu) for _, _, gu in groups])
        _fused[model] = kept
    with torch.no_grad():
        for (qkv, bias, gu), qkv_buf, bias_buf, gu_buf in zip(groups, kept.qkv, kept.qkv_bias, kept.gate_up):
            torch.cat(qkv, out=qkv_buf)
            if bias is not None:
                torch.cat(bias, out=bias_buf)
            torch.cat(gu, out=gu_buf)
    return kept


def _fused_qkv(h: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, n_qk: int, D: int,
               cos: torch.Tensor, sin: torch.Tensor, rope: Callable) -> tuple[torch.Tensor, torch.Tensor]:
    """The fused q/k/v projection of ``h`` (:class:`_Fused`): ``(qk, v)``, the query and key heads
    ``[..., n_qk, D]`` (queries first) with ``rope`` applied, and the values ``[..., kv_heads * D]``."""
    qkv = F.linear(h, weight, bias)
    return rope(qkv[..., :n_qk * D].unflatten(-1, (n_qk, D)), cos, sin), qkv[..., n_qk * D:]


def _fused_gate(h: torch.Tensor, gate_up: torch.Tensor) -> torch.Tensor:
    """``silu(gate(h)) * up(h)`` through the fused gate/up weight (:class:`_Fused`): one matmul."""
    both = F.linear(h, gate_up)
    inner = both.shape[-1] // 2
    return _silu_gate(both[..., :inner], both[..., inner:])


def _padding_bias(keys: torch.Tensor, kv_heads: int, dtype: torch.dtype) -> torch.Tensor:
    """A decode step's attention bias ``[B * kv_heads, 1, S]`` from the keys' padding mask ``[B, S]`` (True = a real
    key): 0 for a real key, -inf for padding, repeated for each KV head (:func:`_decode_attention`'s layout)."""
    B, S = keys.shape
    return torch.zeros((B, 1, S), dtype=dtype, device=keys.device).masked_fill_(
        ~keys.view(B, 1, S), float("-inf")).repeat_interleave(kv_heads, dim=0)


def _decode_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor, scale: float
                      ) -> torch.Tensor:
    """One query position per row, without gradients: ``q`` ``[B, H, 1, D]``, ``k, v`` ``[B, KV, S, D]``, ``bias``
    ``[B * KV, 1, S]`` additive (0 or -inf) -> ``[B, H, 1, D]``. The query heads of a KV group are the rows of one
    small matrix product (grouped-query attention with no repeated keys). Why: SDPA's CPU kernel costs about
    130 us a call at a batch-64 decode step of the demo's model, this 95."""
    B, H, _, D = q.shape
    KV, S = k.shape[1], k.shape[2]
    bias = bias if bias.dtype == q.dtype else bias.to(q.dtype)
    q, k, v = q.reshape(B * KV, H // KV, D), k.reshape(B * KV, S, D), v.reshape(B * KV, S, D)
    if S <= _SHORT_KEYS:
        # products and sums: below 13 keys torch's CPU batched matmul takes a path 2-4x slower than at 13 (torch
        # 2.13, measured at the demo's batch-64 step: 125 against 38 us for the values' product at 10 keys)
        scores = (q.unsqueeze(2) * k.unsqueeze(1)).sum(-1).mul_(scale).add_(bias)
        return (scores.softmax(-1).unsqueeze(-1) * v.unsqueeze(1)).sum(2).view(B, H, 1, D)
    scores = torch.baddbmm(bias, q, k.transpose(1, 2), alpha=scale)
    return torch.bmm(scores.softmax(-1), v).view(B, H, 1, D)


_SHORT_KEYS = 12  # see _decode_attention


def _add_linear(x: torch.Tensor, inp: torch.Tensor, layer: torch.nn.Module, plain: bool) -> torch.Tensor:
    """``x + layer(inp)``: without gradients, in float32 and for a plain ``nn.Linear`` one ``addmm`` (no separate
    add and its temporary). Not in half precision, where HF's two roundings (the product, then the sum) differ
    from addmm's one by more than a float32 tolerance. ``plain``: the forward runs without gradients and without
    autocast (decided once per forward, not per call)."""
    if not plain or type(layer) is not torch.nn.Linear \
            or not (x.dtype == inp.dtype == layer.weight.dtype == torch.float32):
        return x + _linear(inp, layer)
    return _addmm(x.reshape(-1, x.shape[-1]), inp.reshape(-1, inp.shape[-1]), layer.weight.t(), layer.bias
                  ).view(x.shape)


def _addmm(x: torch.Tensor, inp: torch.Tensor, weight_t: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``x + inp @ weight_t (+ bias)`` for 2-D ``x`` and ``inp``: one ``addmm``, the bias added after it."""
    out = torch.addmm(x, inp, weight_t)
    if bias is not None:
        out += bias
    return out


def lean_hidden(plan: LeanPlan, input_ids: torch.Tensor, position_ids: torch.Tensor,
                attention_mask: torch.Tensor | None = None, cache: StaticCache | None = None,
                packed: torch.Tensor | None = None, read: torch.Tensor | None = None,
                read_valid: torch.Tensor | None = None) -> torch.Tensor:
    """Final-norm hidden states ``[B, T, H]`` of the decoder. With ``cache``, the new keys/values are written at
    slots ``cache.length ..`` and attention runs over every filled slot; ``attention_mask`` is then the ``[B,
    cache.length + T]`` padding mask of all slots (prefill: T > 1 adds the causal part; decode: T == 1).

    ``packed`` (``[N]`` long, the flat indices ``b * T + t`` of the real tokens, ascending): every layer but
    attention runs on those N rows only, and the result is their hidden states ``[N, H]``; attention scatters
    them into the ``[B, T]`` grid (zeros at padding, which the mask hides). Why: a rollout's left-padded prompts
    are over half padding in the demo (prefill ran 576 rows for 254 tokens).

    ``read`` (``[B, K]`` long positions, without ``cache`` or ``packed``): only those positions' outputs are
    wanted (a reward model's score at each response's last token), and the result is their hidden states
    ``[B, K, H]``. The last layer then computes keys and values at every position (what the read queries
    attend to) but its queries, attention, output projection and MLP at the read positions only: the same
    values, since no later layer reads the others (a last layer with a dropout in training, such as a LoRA
    dropout, runs in full and is read after, to draw HF's dropout masks). ``read_valid`` (``[B, K]`` bool): only
    those entries of ``read`` are wanted (rows that read fewer positions pad theirs); the last layer's row-wise
    work runs on them alone and the result is ``[N, H]``, in row-major order. With ``packed`` (a rollout's
    prefill), ``read`` is ``[B]``: the index among the packed rows of each row's one read token, its last real
    one; the last layer writes its keys and values to ``cache`` and the result is ``[B, H]``. Why: that is most of the last layer's
    work, over a third of the demo's 2-layer reward model's FLOPs; :func:`causal_lm_logits` reads the positions
    whose logits are kept (SFT's completion, DPO's and PPO's responses)."""
    base = plan.base
    B, T = input_ids.shape
    grid = packed is None
    if read is not None and cache is not None and grid:
        raise ValueError("read with a cache needs packed rows (a rollout's prefill)")
    if not grid:
        input_ids, position_ids = input_ids.reshape(-1)[packed], position_ids.reshape(-1)[packed]
    x = _embed(input_ids, base.embed_tokens)
    if cache is not None:
        cos, sin = cache.rotary(base.rotary_emb, position_ids, x.dtype)
        rope = _rope_signed
    else:
        cos, sin = _rotary_cos_sin(base.rotary_emb, position_ids, x.dtype)
        rope = _rope
    cos, sin = cos.unsqueeze(-2), sin.unsqueeze(-2)  # [B, T, 1, D] (or [N, 1, D]): broadcast over heads
    start = cache.length if cache is not None else 0
    S = start + T  # keys attended to
    is_causal, mask = False, None
    H, KV, D = plan.num_heads, plan.num_kv_heads, plan.head_dim
    bias = None
    if T == 1 and cache is not None and cache.padding is not None and not torch.is_grad_enabled():
        # a decode step of a rollout that gave its cache the whole padding mask: its bias, no mask to build
        bias, attention_mask = cache.padding[:, :, :S], None
    if attention_mask is not None and attention_mask.dim() == 2 and cache is None and T > 1 \
            and bool(attention_mask[:, 0].all()) and bool((attention_mask[:, 1:] <= attention_mask[:, :-1]).all()):
        # right padding only: plain causal attention gives every real position the same keys (padding keys
        # come after every real query), and SDPA's causal kernel needs no [B, T, T] mask
        attention_mask = None
    if attention_mask is None:
        is_causal = T > 1 and bias is None
    elif attention_mask.dim() == 4:
        mask = attention_mask.bool()
    else:
        keys = attention_mask[:, :S].bool()[:, None, None, :]  # [B, 1, 1, S]
        if T == 1:
            mask = keys
        else:
            q = torch.arange(start, S, device=x.device)[:, None]
            k = torch.arange(S, device=x.device)[None, :]
            mask = ((k <= q) & keys) | (k == q)  # [B, 1, T, S]: a padding query sees itself only
    gqa = H != KV
    amp = _autocast_on(x.device)
    plain = not amp and not torch.is_grad_enabled()
    explicit = _explicit_attention(x)
    if T == 1 and cache is not None and mask is not None and not torch.is_grad_enabled():
        # a decode step: the padding mask as an additive bias, made once for every layer
        bias = _padding_bias(mask.view(B, S), KV, x.dtype)

    def heads(t: torch.Tensor, n: int) -> torch.Tensor:  # rows -> [B, n, T, D], attention's layout
        if grid:
            return t.view(B, T, n, D).transpose(1, 2)
        full = t.new_zeros((B * T, n * D))
        full[packed] = t
        return full.view(B, T, n, D).transpose(1, 2)

    def rows(o: torch.Tensor) -> torch.Tensor:  # [B, H, T, D] -> rows of H * D
        o = o.transpose(1, 2).reshape(B, T, H * D)
        return o if grid else o.reshape(B * T, H * D)[packed]

    fused = cache.fused_weights() if cache is not None and plain else None
    # a layer that draws random numbers (a LoRA dropout in training) runs in full, then is read, so that it
    # draws the masks HF's forward draws
    last = len(base.layers) - 1 if read is not None and not _draws_randomness(base.layers[-1]) else -1
    if read is not None:
        # the read rows: [B, K] positions of the grid (-> [N] with read_valid), or [B] packed rows, one per row
        pick = _grid_rows(read, read_valid) if grid else lambda t: t[read][:, None]
        at = read if grid else (packed[read] % T)[:, None]  # their grid positions [B, K]
    for i, layer in enumerate(base.layers):
        a = layer.self_attn
        h = _rms_norm(x, layer.input_layernorm.weight, layer.input_layernorm.variance_epsilon)
        hc = _matmul_input(h) if amp else h
        if i == last:
            x = _read_layer(layer, x, h, hc, pick, read_valid, heads, cache, i, start, cos, sin, rope,
                            _read_mask(mask, is_causal, at, start, S), (H, KV, D), gqa, explicit, plain, amp)
            break
        if fused is not None:
            qk, v = _fused_qkv(hc, fused.qkv[i], fused.qkv_bias[i], H + KV, D, cos, sin, rope)
            q, k = qk[..., :H, :].flatten(-2), qk[..., H:, :].flatten(-2)
        else:
            q = rope(_linear(hc, a.q_proj, h).unflatten(-1, (H, D)), cos, sin).flatten(-2)
            k = rope(_linear(hc, a.k_proj, h).unflatten(-1, (KV, D)), cos, sin).flatten(-2)
            v = _linear(hc, a.v_proj, h)
        q, k, v = heads(q, H), heads(k, KV), heads(v, KV)
        if cache is not None:
            k, v = cache.write(i, k, v, start)
        if bias is not None:
            o = _decode_attention(q, k, v, bias, a.scaling)
        else:
            o = _attention(q, k, v, mask, is_causal, a.scaling, gqa, explicit)
        x = _add_linear(x, rows(o), a.o_proj, plain)
        x = _mlp_block(layer, x, plain, amp, None if fused is None else fused.gate_up[i])
    if cache is not None:
        cache.length = S
    if read is not None and last < 0:  # the last layer ran in full: its read rows
        x = pick(x)
    x = x[:, 0] if read is not None and not grid else x  # packed: one read row each, [B, H]
    return _rms_norm(x, base.norm.weight, base.norm.variance_epsilon)


def _mlp_block(layer: torch.nn.Module, x: torch.Tensor, plain: bool, amp: bool,
               gate_up: torch.Tensor | None = None) -> torch.Tensor:
    """A decoder layer's second half on its residual stream ``x``: ``x + down(silu(gate(n)) * up(n))`` with ``n``
    the post-attention RMSNorm of ``x``; ``gate_up``: the two projections' fused weight (a rollout's, see
    :func:`_fused_weights`), one matmul instead of two."""
    m = layer.mlp
    h = _rms_norm(x, layer.post_attention_layernorm.weight, layer.post_attention_layernorm.variance_epsilon)
    hc = _matmul_input(h) if amp else h
    if gate_up is not None:
        gated = _fused_gate(hc, gate_up)
    else:
        gated = _silu_gate(_linear(hc, m.gate_proj, h), _linear(hc, m.up_proj, h))
    return _add_linear(x, gated, m.down_proj, plain)


def _grid_rows(read: torch.Tensor, valid: torch.Tensor | None) -> Callable[[torch.Tensor], torch.Tensor]:
    """``[B, T, ...] -> [B, K, ...]`` at the positions ``read`` ``[B, K]`` (-> ``[N, ...]`` at ``valid``'s
    True entries)."""
    B, K = read.shape

    def pick(t: torch.Tensor) -> torch.Tensor:
        t = t.expand(B, *t.shape[1:])  # (position ids, and so the rotary tables, may be one row for all)
        t = t.gather(1, read.view(B, K, *[1] * (t.dim() - 2)).expand(B, K, *t.shape[2:]))
        return t if valid is None else t[valid]

    return pick


def _read_mask(mask: torch.Tensor | None, is_causal: bool, at: torch.Tensor, start: int, S: int
               ) -> torch.Tensor | None:
    """The attention mask of queries at grid positions ``at`` ``[B, K]`` only: ``mask``'s rows at them ``[B, 1,
    K, S]`` (``[B, 1, T, S]``, or ``[B, 1, 1, S]`` as it is), or under ``is_causal`` the keys up to each query's
    position ``start + at``; None when every key is seen."""
    if mask is not None:
        return mask if mask.shape[2] == 1 else \
            mask.gather(2, at[:, None, :, None].expand(-1, mask.shape[1], -1, mask.shape[-1]))
    if is_causal:
        return torch.arange(S, device=at.device)[None, None, None, :] <= (start + at)[:, None, :, None]
    return None


def _draws_randomness(module: torch.nn.Module) -> bool:
    return module.training and any(isinstance(m, torch.nn.Dropout) and m.p > 0 for m in module.modules())


def _read_layer(layer: torch.nn.Module, x: torch.Tensor, h: torch.Tensor, hc: torch.Tensor, pick: Callable,
                valid: torch.Tensor | None, heads: Callable, cache: StaticCache | None, i: int, start: int,
                cos: torch.Tensor, sin: torch.Tensor, rope: Callable, rows: torch.Tensor | None,
                shape: tuple[int, int, int], gqa: bool, explicit: bool, plain: bool, amp: bool) -> torch.Tensor:
    """:func:`lean_hidden`'s last layer at its read rows only: ``x`` its input, ``h`` / ``hc`` its normed input
    (and that cast for the matmuls), ``pick`` the read rows of a per-row tensor (``[B, K, ...]``, or ``[N, ...]``
    at ``valid``'s True entries), ``rows`` their attention mask (:func:`_read_mask`) -> the layer's output at
    them. Keys and values come from every position (written to ``cache`` when given: a rollout's prefill); the
    queries, attention, output projection and MLP from the read rows (a query's keys are what they are in the
    full layer)."""
    a = layer.self_attn
    H, KV, D = shape
    k = heads(rope(_linear(hc, a.k_proj, h).unflatten(-1, (KV, D)), cos, sin).flatten(-2), KV)  # [B, KV, T, D]
    v = heads(_linear(hc, a.v_proj, h), KV)
    if cache is not None:
        k, v = cache.write(i, k, v, start)
    h_read = pick(h)
    hc_read = h_read if hc is h else pick(hc)
    q = rope(_linear(hc_read, a.q_proj, h_read).unflatten(-1, (H, D)), pick(cos), pick(sin))
    if valid is not None:  # the valid rows back into the [B, K] grid, for attention (zeros at the others)
        q = q.new_zeros((*valid.shape, H, D)).masked_scatter(valid[..., None, None], q)
    o = _attention(q.transpose(1, 2), k, v, rows, False, a.scaling, gqa, explicit).transpose(1, 2).flatten(2)
    x = _add_linear(pick(x), o if valid is None else o[valid], a.o_proj, plain)
    return _mlp_block(layer, x, plain, amp)


def causal_lm_logits(model: torch.nn.Module, input_ids: torch.Tensor, attention_mask: torch.Tensor | None,
                     position_ids: torch.Tensor, logits_to_keep: torch.Tensor | int | None = None) -> torch.Tensor:
    """A causal LM's logits without a cache: ``[B, T, V]``; with a ``[B, T]`` bool ``logits_to_keep``, the kept
    positions only, ``[N, V]`` in row-major order; with an int ``n``, the last ``n`` positions ``[B, n, V]``
    (transformers' ``logits_to_keep`` contract). The lean forward where :func:`lean_plan` allows, else HF's."""
    lean = _lean_call(model, "lm_head", input_ids.shape[1])
    if lean is None:
        extra = {} if logits_to_keep is None else {"logits_to_keep": logits_to_keep}
        return model(input_ids=input_ids, attention_mask=attention_mask, position_ids=position_ids,
                     use_cache=False, **extra).logits
    plan, context, fp32 = lean
    with context():
        B, T = input_ids.shape
        if isinstance(logits_to_keep, torch.Tensor):
            # the last layer at the kept positions only (lean_hidden's read): each row's kept positions first,
            # in order, padded to the row with the most by positions that are computed and dropped
            # (only where that skips real work: a language-modelling batch keeps all but each row's last position)
            counts = logits_to_keep.sum(-1)
            K = int(counts.max()) if B else 0
            if 0 < K < T and int(counts.sum()) <= _READ_AT_MOST * B * T:
                read = torch.sort((~logits_to_keep).to(torch.uint8), dim=-1, stable=True).indices[:, :K]
                valid = torch.arange(K, device=read.device) < counts[:, None]
                # [N, H] in row-major order, as the full forward's h[logits_to_keep]
                h = lean_hidden(plan, input_ids, position_ids, attention_mask, read=read, read_valid=valid)
            else:
                h = lean_hidden(plan, input_ids, position_ids, attention_mask)[logits_to_keep]
        elif logits_to_keep and logits_to_keep < T:
            read = torch.arange(T - logits_to_keep, T, device=input_ids.device).expand(B, -1)
            h = lean_hidden(plan, input_ids, position_ids, attention_mask, read=read)
        else:
            h = lean_hidden(plan, input_ids, position_ids, attention_mask)
        logits = lean_logits(plan, h)
        return logits.float() if fp32 else logits


def classifier_scores(model: torch.nn.Module, input_ids: torch.Tensor, attention_mask: torch.Tensor | None,
                      position_ids: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor | None:
    """A Llama-family sequence-classification model's score head through the lean forward, computed only where
    it is read: at ``index`` (``[B, K]`` positions -> ``[B, K, num_labels]``), or with ``index=None`` at the
    position HF's forward pools (the rightmost token that is not ``pad_token_id``) -> ``[B, num_labels]``, which
    is what ``model(...).logits`` returns. None when the lean forward cannot run ``model``: the caller runs
    HF's forward (a DDP wrapper, another architecture, ``off``)."""
    lean = _lean_call(model, "score", input_ids.shape[1])
    if lean is None:
        return None
    plan, context, fp32 = lean
    with context():
        B, T = input_ids.shape
        at = index
        if at is None:
            pad = plan.model.config.get_text_config().pad_token_id
            if pad is None and B != 1:
                raise ValueError("Cannot handle batch sizes > 1 if no padding token is defined.")  # HF's rule
            at = torch.full((B,), T - 1, device=input_ids.device, dtype=torch.long) if pad is None else \
                (torch.arange(T, device=input_ids.device) * (input_ids != pad)).argmax(-1)
            at = at[:, None]
        picked = lean_hidden(plan, input_ids, position_ids, attention_mask, read=at)  # [B, K, H]
        scores = _linear(picked, plan.model.score)
        scores = scores.float() if fp32 else scores
        return scores if index is not None else scores[:, 0]


def _lean_call(model: torch.nn.Module, head: str, width: int
               ) -> tuple[LeanPlan, Callable[[], ContextManager], bool] | None:
    """``(plan, context, fp32)`` when this call of ``model`` (a row of ``width`` tokens, read through ``head``) can
    take the lean forward, else None. The context is the one the model's own call runs in: none, or for
    :class:`rlhf.adapters.AdapterDisabled` (the LoRA reference: the policy with its adapter off, without
    gradients) its ``active()``, and the plan is then the wrapped peft model's. ``fp32``: the model's forward is
    accelerate's mixed-precision patch, whose outputs are float32, so the lean outputs are cast to it too."""
    from rlhf.adapters import AdapterDisabled  # here: rlhf.adapters imports the model stack

    target, context = (model.model, model.active) if isinstance(model, AdapterDisabled) else \
        (model, contextlib.nullcontext)
    plan = lean_plan(target)
    if plan is None or plan.head != head or not lean_usable(plan, width):
        return None
    return plan, context, any(_amp_patched(m) for m in (plan.outer_ref(), plan.model))


# causal_lm_logits reads the last layer at the kept positions when they are at most this share of the batch's
_READ_AT_MOST = 0.75


def lean_logits(plan: LeanPlan, hidden: torch.Tensor) -> torch.Tensor:
    """The LM head on final-norm hidden states from :func:`lean_hidden`: ``[..., H] -> [..., V]``."""
    return _linear(hidden, plan.model.lm_head)
