"""Adam for texture maps, with optimizer state that stays small as the maps grow.

Plain Adam keeps two fp32 moments per texel channel: at 4096² with all four maps
(8 channels) that is 1 GiB on top of the 0.5 GiB of maps and 0.5 GiB of gradients.
:class:`TextureAdam` is the same update rule (Kingma & Ba; PyTorch's defaults:
β = (0.9, 0.999), ε = 1e-8, bias correction) with three memory changes:

- the first moment ``exp_avg`` is stored in bfloat16 (its EMA weight 0.1 is far
  above bf16's rounding step; the update itself is computed in fp32);
- the second moment ``exp_avg_sq`` is per texel (``block = 1``, the default; issue #23)
  and stored in ``v_dtype``: fp32, or bfloat16 written with *stochastic rounding*
  (round-to-nearest would freeze it: β₂'s 0.1 % change per step is below bf16's
  half-ulp of 0.2 %; rounding up with probability equal to the remainder keeps the
  EMA unbiased). The random bits come from a generator seeded by (step, map, chunk),
  so a resumed run repeats an uninterrupted one bit for bit;
- ``block = 2`` (the pre-#23 default, kept for measurements) shares one fp32 second
  moment per 2×2 block (the mean of g²): measured 6.3 dB below Adam on the gmm mesh
  test, since a texel alone in its block takes 2× Adam's step and a neighbour of a
  large-gradient texel 0.31×;
- with ``fused=True`` each map is updated the moment its gradient is complete
  (``register_post_accumulate_grad_hook``) and its gradient is freed, so at most
  one map's gradient exists at a time; the update runs over row chunks, so no
  full-size temporaries are made. A map sampled by castex's renderer
  (castex.render.texture_sampling.sample_maps) does not even get a gradient tensor:
  the sampler hands over a :class:`~castex.render.texture_sampling.MapGradient` that makes
  the gradient in row blocks, and each chunk updates the map as it is made (issue #23's
  memory goal: no full-size gradient in the step). That needs the sampling to be the map's only
  differentiable use in the backward; a second use raises instead of updating twice.

State is a dict of tensors per parameter (``step``, ``exp_avg``, ``exp_avg_sq``),
so ``state_dict()`` serializes with safetensors like the maps do. A non-finite
gradient is never applied: that map is left as it was and the step is reported in
:attr:`TextureAdam.nonfinite` (with ``fused=True`` maps whose gradient finished
earlier in the same backward keep their update).
"""

from __future__ import annotations

import random
from typing import Iterable

import torch

from .render.texture_sampling import GRAD_SINK_ATTR, MapGradient

CHUNK_ELEMENTS = 1 << 20  # ~1M values per chunk: 4 MiB fp32 temporaries


class TextureAdam(torch.optim.Optimizer):
    """Adam with a bf16 first moment and a per-texel (or block-averaged) second moment (see module docstring).

    params: tensors ``[H, W, C]`` (texture maps, channels last) or any other shape
    (those get a per-element second moment, ``block = 1``).
    v_dtype: ``torch.float32`` or ``torch.bfloat16`` (stochastically rounded) for ``exp_avg_sq``;
    None: bf16 per texel, fp32 per block (blocks are only kept for comparisons).
    """

    def __init__(self, params: Iterable[torch.Tensor], lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8, block: int = 1, fused: bool = False, v_dtype: torch.dtype | None = None):
        v_dtype = v_dtype or (torch.bfloat16 if block == 1 else torch.float32)
        if lr < 0 or eps < 0 or not (0 <= betas[0] < 1 and 0 <= betas[1] < 1) or block < 1 \
                or v_dtype not in (torch.float32, torch.bfloat16) or (block > 1 and v_dtype != torch.float32):
            raise ValueError(f"invalid TextureAdam settings lr={lr} betas={betas} eps={eps} block={block} v_dtype={v_dtype}")
        super().__init__(params, dict(lr=lr, betas=tuple(betas), eps=eps, block=int(block)))
        self.v_dtype = v_dtype
        self._dither: torch.Tensor | None = None  # stochastic rounding's random integers (see _store_v)
        self.fused = bool(fused)
        self.nonfinite: list[int] = []  # indices (in param order) of maps skipped since the last zero_grad
        self._hooks = []
        self._sinks = []  # the grad sinks this optimizer set on its maps
        self._sunk: set[int] = set()  # id() of maps updated from a sampler's MapGradient in this backward
        if self.fused:
            for group in self.param_groups:
                for p in group["params"]:
                    self._hooks.append(p.register_post_accumulate_grad_hook(self._apply_now))
                    # the renderer's sampler looks this up on the leaf (newest optimizer wins)
                    setattr(p, GRAD_SINK_ATTR, self._sink_for(p))

    def remove_hooks(self) -> None:
        """Unhook this optimizer from its maps (post-accumulate hooks and the sampler's grad sinks), for when
        another optimizer takes the same maps over: a leftover hook would take their gradients first."""
        for hook in self._hooks:
            hook.remove()
        self._hooks = []
        for group in self.param_groups:
            for p in group["params"]:
                if any(getattr(p, GRAD_SINK_ATTR, None) is sink for sink in self._sinks):
                    delattr(p, GRAD_SINK_ATTR)
        self._sinks = []

    def _sink_for(self, p: torch.Tensor):
        def sink(grad: MapGradient) -> None:
            self._apply_lazy(p, grad)
        self._sinks.append(sink)  # remove_hooks takes away only its own
        return sink

    def _apply_lazy(self, p: torch.Tensor, grad: MapGradient) -> None:
        """The sampler's sink: update ``p`` chunk by chunk from a gradient made on demand."""
        if id(p) in self._sunk:
            raise RuntimeError("TextureAdam(fused=True): a map was sampled twice in one backward; the in-backward "
                               "update needs one sample_maps call per map and step (or use fused=False)")
        self._sunk.add(id(p))
        group = self._group_of(p)
        with torch.no_grad():
            if self.block_of(p, group["block"]) > 1:
                self._update(p, grad.dense(), group)
            else:
                self._update(p, grad, group)

    def _apply_now(self, p: torch.Tensor) -> None:
        """The fused hook: update ``p`` from its finished gradient and free it.

        The group is looked up on each call: ``load_state_dict`` replaces the group dicts
        (and LR schedulers write the new ones)."""
        grad, p.grad = p.grad, None
        if grad is not None:
            if id(p) in self._sunk:
                raise RuntimeError("TextureAdam(fused=True): a map the renderer's sampler already updated in this "
                                   "backward got a second gradient from another use; use fused=False for such a loss")
            self._update(p, grad, self._group_of(p))

    def _group_of(self, p: torch.Tensor) -> dict:
        for group in self.param_groups:
            if any(q is p for q in group["params"]):
                return group
        raise KeyError("parameter is not managed by this optimizer")

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.nonfinite = []
        self._sunk.clear()
        super().zero_grad(set_to_none=set_to_none)

    @torch.no_grad()
    def step(self, closure=None):
        """Apply the pending gradients (none are pending with ``fused=True``: backward applied them)."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is not None:
                    grad, p.grad = p.grad, None
                    self._update(p, grad, group)
        self._sunk.clear()
        return loss

    # --- the update -------------------------------------------------------------------
    def _param_index(self, p: torch.Tensor) -> int:
        i = 0
        for group in self.param_groups:
            for q in group["params"]:
                if q is p:
                    return i
                i += 1
        return -1

    @staticmethod
    def block_of(p: torch.Tensor, block: int) -> int:
        """The second-moment block actually used for ``p`` (1 unless ``[H, W, C]`` with H, W divisible)."""
        if p.ndim == 3 and block > 1 and p.shape[0] % block == 0 and p.shape[1] % block == 0:
            return block
        return 1

    def _init_state(self, p: torch.Tensor, block: int) -> dict:
        state = self.state[p]
        if not state:
            b = self.block_of(p, block)
            v_shape = (p.shape[0] // b, p.shape[1] // b, p.shape[2]) if b > 1 else tuple(p.shape)
            state["step"] = torch.zeros((), dtype=torch.float32)
            state["exp_avg"] = torch.zeros_like(p, dtype=torch.bfloat16, memory_format=torch.contiguous_format)
            state["exp_avg_sq"] = torch.zeros(v_shape, dtype=self.v_dtype, device=p.device)
        return state

    def _store_v(self, dst: torch.Tensor, v: torch.Tensor, seed: int) -> None:
        """``dst[...] = v`` (``v``: an fp32 temporary, clobbered): exact into fp32, stochastically rounded into bf16.

        bf16 is the top half of an fp32: adding a uniform 16-bit integer to the bits and truncating
        rounds up with probability (remainder / ulp), i.e. unbiased. The integers are a fixed random
        table (made once, seeded) rotated by an offset and XOR-ed with a constant, both drawn from
        ``seed``: drawing fresh ones with torch.randint cost 25× the update (39 ms per 1M values on
        the 2-core CPU, 5 s per 4K step); any fixed element still gets a uniform, step-to-step
        independent integer, which is all the rounding needs."""
        if dst.dtype == torch.float32:
            dst.copy_(v)
            return
        n = v.numel()
        if self._dither is None or self._dither.device != v.device:
            gen = torch.Generator(device="cpu").manual_seed(0x5EED)
            self._dither = torch.randint(0, 1 << 16, (CHUNK_ELEMENTS,), generator=gen, dtype=torch.int32).to(v.device)
        rng = random.Random(seed)
        off, xor = rng.randrange(CHUNK_ELEMENTS), rng.randrange(1 << 16)
        table = self._dither
        head = min(n, CHUNK_ELEMENTS - off)
        bits = v.view(-1).view(torch.int32)
        bits[:head].add_(table[off:off + head] ^ xor)
        if n > head:
            bits[head:].add_(table[:n - head] ^ xor)
        dst.copy_(bits.bitwise_and_(-65536).view(torch.float32).view(dst.shape))

    @torch.no_grad()
    def _update(self, p: torch.Tensor, grad: "torch.Tensor | MapGradient", group: dict) -> None:
        """Adam on ``p`` from ``grad``: a tensor, or (block 1) a MapGradient read in flat chunks."""
        lazy = isinstance(grad, MapGradient)
        if lazy:  # its bound proves finiteness (always, in practice), else one extra pass looks
            finite = grad.finite or all(bool(torch.isfinite(c).all()) for c in grad.flat_chunks(CHUNK_ELEMENTS))
        else:
            flat = grad.reshape(-1)  # finiteness checked in chunks: a full-size bool mask is 48 MiB for a 4K kd map
            finite = all(bool(torch.isfinite(flat[s:s + CHUNK_ELEMENTS]).all())
                         for s in range(0, flat.numel(), CHUNK_ELEMENTS))
        if not finite:
            self.nonfinite.append(self._param_index(p))
            return
        state = self._init_state(p, group["block"])
        beta1, beta2 = group["betas"]
        state["step"] += 1
        t = float(state["step"])
        step_size = group["lr"] / (1.0 - beta1 ** t)
        bc2_sqrt = (1.0 - beta2 ** t) ** 0.5
        m_all, v_all = state["exp_avg"], state["exp_avg_sq"]
        b = self.block_of(p, group["block"])
        if b == 1:  # any shape: flat chunks
            pf, mf, vf = p.view(-1), m_all.view(-1), v_all.view(-1)
            seed = (int(t) * 1_000_003 + self._param_index(p)) * 65_537
            if lazy:
                chunks = grad.flat_chunks(CHUNK_ELEMENTS)
            else:
                gf = grad.reshape(-1)
                chunks = (gf[s:s + CHUNK_ELEMENTS] for s in range(0, pf.numel(), CHUNK_ELEMENTS))
            for s, g in zip(range(0, pf.numel(), CHUNK_ELEMENTS), chunks, strict=True):
                sl = slice(s, s + CHUNK_ELEMENTS)
                m = mf[sl].float().lerp_(g, 1.0 - beta1)
                mf[sl].copy_(m)
                v = vf[sl].float().mul_(beta2).addcmul_(g, g, value=1.0 - beta2)
                self._store_v(vf[sl], v, seed + s // CHUNK_ELEMENTS)
                denom = v.sqrt().div_(bc2_sqrt).add_(group["eps"])  # the update uses the unrounded fp32 v
                pf[sl].addcdiv_(m, denom, value=-step_size)
            return
        h, w, c = p.shape
        rows = max(b, (CHUNK_ELEMENTS // max(1, w * c)) // b * b)
        for r0 in range(0, h, rows):
            r1 = min(h, r0 + rows)
            g = grad[r0:r1]  # [R, W, C]
            m = m_all[r0:r1].float().lerp_(g, 1.0 - beta1)
            m_all[r0:r1].copy_(m)
            nb = (r1 - r0) // b
            g2 = (g * g).view(nb, b, w // b, b, c).mean(dim=(1, 3))  # [R/b, W/b, C] block mean of g²
            v = v_all[r0 // b:r1 // b]
            v.mul_(beta2).add_(g2, alpha=1.0 - beta2)
            denom = v.sqrt().div_(bc2_sqrt).add_(group["eps"])  # [R/b, W/b, C]
            denom = denom[:, None, :, None, :].expand(nb, b, w // b, b, c).reshape(r1 - r0, w, c)
            p[r0:r1].addcdiv_(m, denom, value=-step_size)

    # --- checkpoints: keep the state's dtypes ------------------------------------------------
    def load_state_dict(self, state_dict: dict) -> None:
        """Load, then restore the bf16 first moment (torch casts floating state to the parameter's dtype)."""
        super().load_state_dict(state_dict)
        for group in self.param_groups:
            for p in group["params"]:
                state = self.state.get(p)
                if not state:
                    continue
                b = self.block_of(p, group["block"])
                v_shape = (p.shape[0] // b, p.shape[1] // b, p.shape[2]) if b > 1 else tuple(p.shape)
                if tuple(state.get("exp_avg_sq", torch.empty(0)).shape) != v_shape or \
                        tuple(state.get("exp_avg", torch.empty(0)).shape) != tuple(p.shape):
                    raise ValueError("optimizer state does not match TextureAdam's layout for these maps")
                state["exp_avg"] = state["exp_avg"].to(torch.bfloat16)
                state["exp_avg_sq"] = state["exp_avg_sq"].to(self.v_dtype)
                state["step"] = torch.as_tensor(state["step"], dtype=torch.float32).cpu()
