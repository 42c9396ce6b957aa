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
    h = x.float()
    h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + eps)
    return weight * h.to(x.dtype)


def _rotate_half(x: torch.Tensor) -> torch.Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat((-x2, x1), dim=-1)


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


class StaticCache:
    """Pre-allocated keys and values ``[B, kv_heads, capacity, head_dim]`` per layer; ``length`` slots filled.
    Decoding writes one slot per step instead of concatenating (no reallocation, no cache-object bookkeeping)."""

    def __init__(self, plan: LeanPlan, capacity: int):
        self.capacity = capacity
        n = len(plan.base.layers)
        # allocated at the first write, with the keys' own dtype (bf16 under autocast) and batch size
        self.keys: list[torch.Tensor | None] = [None] * n
        self.values: list[torch.Tensor | None] = [None] * n
        self.length = 0

    def write(self, i: int, k: torch.Tensor, v: torch.Tensor, start: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Store layer ``i``'s new keys/values at slots ``start..``; return every filled slot's."""
        if self.keys[i] is None:
            B, KV, _, D = k.shape
            self.keys[i] = k.new_empty((B, KV, self.capacity, D))
            self.values[i] = v.new_empty((B, KV, self.capacity, D))
        end = start + k.shape[2]
        self.keys[i][:, :, start:end] = k
        self.values[i][:, :, start:end] = v
        return self.keys[i][:, :, :end], self.values[i][:, :, :end]

    def select_rows(self, rows: torch.Tensor) -> None:
        """Keep only ``rows`` of the batch (finished rows dropped): one copy of the filled slots."""
        L = self.length
        for store in (self.keys, self.values):
            for i, t in enumerate(store):
                if t is None:
                    continue
                new = t.new_empty((rows.numel(), *t.shape[1:]))
                new[:, :, :L] = t[rows, :, :L]
                store[i] = new


def lean_hidden(plan: LeanPlan, input_ids: torch.Tensor, position_ids: torch.Tensor,
                attention_mask: torch.Tensor | None = None, cache: StaticCache | None = None) -> torch.Tensor:
    """Final-norm hidden states ``[B, T, H]`` of the decoder. With ``cache``, the new keys/values are written at
    slots ``cache.length ..`` and attention runs over every filled slot; ``attention_mask`` is then the ``[B,
    cache.length + T]`` padding mask of all slots (prefill: T > 1 adds the causal part; decode: T == 1)."""
    base = plan.base
    B, T = input_ids.shape
    x = _embed(input_ids, base.embed_tokens)
    rot = base.rotary_emb
    freqs = position_ids[..., None].float() * rot.inv_freq.to(device=x.device, dtype=torch.float)
    emb = torch.cat((freqs, freqs), dim=-1)
    scale = rot.attention_scaling
    cos = (emb.cos() * scale if scale != 1.0 else emb.cos()).to(x.dtype)[:, None]  # [B, 1, T, D]
    sin = (emb.sin() * scale if scale != 1.0 else emb.sin()).to(x.dtype)[:, None]
    start = cache.length if cache is not None else 0
    S = start + T  # keys attended to
    is_causal, mask = False, None
    if attention_mask is not None and attention_mask.dim() == 2 and cache is None and T > 1 \
            and bool(attention_mask[:, 0].all()) and bool((attention_mask[:, 1:] <= attention_mask[:, :-1]).all()):
        # right padding only: plain causal attention gives every real position the same keys (padding keys
        # come after every real query), and SDPA's causal kernel needs no [B, T, T] mask
        attention_mask = None
    if attention_mask is None:
        is_causal = T > 1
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
    H, KV, D = plan.num_heads, plan.num_kv_heads, plan.head_dim
    gqa = H != KV
    explicit = _explicit_attention(x)
    for i, layer in enumerate(base.layers):
        a = layer.self_attn
        h = _rms_norm(x, layer.input_layernorm.weight, layer.input_layernorm.variance_epsilon)
        hc = _matmul_input(h)
        q = _linear(hc, a.q_proj, h).view(B, T, H, D).transpose(1, 2)
        k = _linear(hc, a.k_proj, h).view(B, T, KV, D).transpose(1, 2)
        v = _linear(hc, a.v_proj, h).view(B, T, KV, D).transpose(1, 2)
        q = q * cos + _rotate_half(q) * sin
        k = k * cos + _rotate_half(k) * sin
        if cache is not None:
            k, v = cache.write(i, k, v, start)
        o = _attention(q, k, v, mask, is_causal, a.scaling, gqa, explicit)
        x = x + _linear(o.transpose(1, 2).reshape(B, T, H * D), a.o_proj)
        m = layer.mlp
        h = _rms_norm(x, layer.post_attention_layernorm.weight, layer.post_attention_layernorm.variance_epsilon)
        hc = _matmul_input(h)
        x = x + _linear(_silu_gate(_linear(hc, m.gate_proj, h), _linear(hc, m.up_proj, h)), m.down_proj)
    if cache is not None:
        cache.length = S
    return _rms_norm(x, base.norm.weight, base.norm.variance_epsilon)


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
        h = lean_hidden(plan, input_ids, position_ids, attention_mask)
        if isinstance(logits_to_keep, torch.Tensor):
            h = h[logits_to_keep]
        elif logits_to_keep:
            h = h[:, -logits_to_keep:]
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
        h = lean_hidden(plan, input_ids, position_ids, attention_mask)
        B, T = input_ids.shape
        at = index
        if at is None:
            pad = plan.model.config.get_text_config().pad_token_id
            if pad is None and B != 1:
                raise ValueError("Cannot handle batch sizes > 1 if no padding token is defined.")  # HF's rule
            at = torch.full((B,), T - 1, device=h.device, dtype=torch.long) if pad is None else \
                (torch.arange(T, device=h.device) * (input_ids != pad)).argmax(-1)
            at = at[:, None]
        picked = h.gather(1, at[..., None].expand(-1, -1, h.shape[-1]))  # [B, K, H]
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


def lean_logits(plan: LeanPlan, hidden: torch.Tensor) -> torch.Tensor:
    """The LM head on final-norm hidden states from :func:`lean_hidden`: ``[..., H] -> [..., V]``."""
    return _linear(hidden, plan.model.lm_head)
