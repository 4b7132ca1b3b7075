"""Building blocks shared by both world models: conv encoder/decoder, MLP, a PyTorch-layout GRU cell.

Images are channels-last (..., H, W, C). Convolutions use VALID padding so the sizes of the anchors
(64 -> 31 -> 14 -> 6 -> 2 down, 1 -> 5 -> 13 -> 30 -> 64 up) and their parameter counts carry over exactly.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from worldmodel.config import DecoderConfig, EncoderConfig

def _grad_from_output(f, grad):
    """``f`` whose gradient ``grad(y, g)`` reads its output y, not its input. Why: the output is kept for the next
    layer's gradient anyway, while the library's activations also keep their input or masks of it (per conv layer
    arrays of the activation's shape, stacked over the CPU decoder's pieces: for the TSSM's ELU ≈ 1 GB a batch, a
    full update's peak 9.1 -> 8.2 GB)."""
    act = jax.custom_vjp(f)

    def fwd(x):
        y = f(x)
        return y, y

    act.defvjp(fwd, lambda y, g: (grad(y, g).astype(g.dtype),))
    return act


relu = _grad_from_output(lambda x: jnp.maximum(x, 0), lambda y, g: jnp.where(y > 0, g, 0))
# exp(x) = y + 1 where x <= 0; the lambda keeps custom_vjp from passing jax.nn.elu's alpha argument as well
elu = _grad_from_output(lambda x: jax.nn.elu(x), lambda y, g: jnp.where(y > 0, g, g * (y + 1)))

ACTS = {"relu": relu, "elu": elu}


def dropout(x, rate: float, key):
    """Inverted dropout; identity when ``key`` is None (evaluation) or rate is 0."""
    if key is None or rate == 0.0:
        return x
    keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
    return jnp.where(keep, x / (1.0 - rate), 0.0)


# Frames per piece when the CPU backend runs the decoder piece by piece, so each piece's col2im buffers stay small
# (full TSSM update on the 2-core AMD CPU: 16.8 s and 8.3 GB peak memory in pieces of 50, 17.7-18.4 s and 17.7 GB
# whole); pieces of 10 keep them in cache (2-core Zen 5: RSSM update 3.19 -> 2.88 s, TSSM 6.52 -> 6.15 s against
# 50; docs/benchmarks.md). The encoder gains nothing from it.
CPU_FRAMES_PER_PIECE = 10


def _flat_apply(fn, x, event_dims: int, pieces: bool = False):
    """Apply ``fn`` to ``x`` with all leading (batch, time) axes folded into one; with ``pieces`` on the CPU
    backend, ``CPU_FRAMES_PER_PIECE`` frames at a time (``fn`` must treat frames independently)."""
    lead = x.shape[: x.ndim - event_dims]
    x = x.reshape((-1,) + x.shape[x.ndim - event_dims:])
    n, k = x.shape[0], CPU_FRAMES_PER_PIECE
    if pieces and n > k and not _library_layer(None):
        m = -(-n // k)
        xs = jnp.pad(x, [(0, m * k - n)] + [(0, 0)] * event_dims).reshape((m, k) + x.shape[1:])
        y = jax.lax.map(fn, xs)
        y = y.reshape((m * k,) + y.shape[2:])[:n]
    else:
        y = fn(x)
    return y.reshape(lead + y.shape[1:])


def lecun_normal(key, shape, dtype=jnp.float32):
    """Flax's default kernel initialiser (truncated normal within 2 std, variance 1 / fan-in, fan-in = every axis
    but the last), drawn with NumPy from the bits of ``key``. Why on the host: each kernel shape would otherwise
    compile its own XLA truncated-normal program, ~0.8 s apiece on a 2-core CPU (building the tiny RSSM: 14.5 s
    against 1.3 s). Under tracing (``nnx.eval_shape``, ``jit``) the key has no bits and JAX's initialiser is used."""
    try:
        bits = np.asarray(jax.random.key_data(key))
    except jax.errors.TracerArrayConversionError:
        return nnx.initializers.lecun_normal()(key, shape, dtype)
    rng = np.random.default_rng(bits.ravel())
    x = rng.standard_normal(shape)
    while (out := np.abs(x) > 2.0).any():
        x[out] = rng.standard_normal(int(out.sum()))
    # 0.8796... is the std of a unit normal truncated to [-2, 2]: rescale so the kept draws have variance 1 / fan-in.
    std = 1.0 / math.sqrt(math.prod(shape[:-1])) / 0.87962566103423978
    return jnp.asarray(x * std, dtype)


def linear(in_dim: int, out_dim: int, *, dtype=jnp.float32, out_dtype=jnp.float32, rngs: nnx.Rngs,
           **kw) -> nnx.Linear:
    """A dense layer whose matmul takes ``dtype`` inputs, accumulates in float32 and returns ``out_dtype``. Why
    float32 out by default: on XLA's CPU backend a bfloat16 x bfloat16 -> float32 dot runs 3-6x faster than a
    float32 one (AMX through oneDNN on this project's Xeon) while a bfloat16 -> bfloat16 one runs 3x slower
    (docs/worldmodel.md); GPUs accumulate in float32 either way (``model.activation_dtype``)."""
    kw.setdefault("kernel_init", lecun_normal)
    return nnx.Linear(in_dim, out_dim, dtype=dtype, preferred_element_type=out_dtype, rngs=rngs, **kw)


def dense(layer: nnx.Linear, x, kernel, bias):
    """``x @ kernel + bias`` computed exactly as ``layer`` computes its own (dtypes, precision, accumulation)."""
    x, kernel, bias = layer.promote_dtype((x, kernel, bias), dtype=layer.dtype)
    y = layer.dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ())), precision=layer.precision,
                          preferred_element_type=layer.preferred_element_type)
    return y if bias is None else y + bias


def linear_blocks(layer: nnx.Linear, x, blocks: int) -> list:
    """``layer(x)`` as ``blocks`` equal column blocks, one matmul each. Why: XLA drops a matmul whose output
    nothing reads, but not half of one (planning reads a Gaussian's mean, never its std)."""
    kernel, bias = layer.kernel[...], layer.bias[...]
    n = kernel.shape[1] // blocks
    return [dense(layer, x, kernel[:, i * n:(i + 1) * n], bias[i * n:(i + 1) * n]) for i in range(blocks)]


def linear_on_parts(layer: nnx.Linear, parts):
    """``layer(concatenate(parts, -1))`` as a sum of one matmul per part, without building the concatenation (a
    copy of every candidate's features in each CEM iteration)."""
    kernel, bias = layer.kernel[...], layer.bias[...]
    rows = np.cumsum([0] + [x.shape[-1] for x in parts])
    terms = [dense(layer, x, kernel[a:b], bias if a == 0 else None) for x, a, b in zip(parts, rows, rows[1:])]
    return sum(terms[1:], terms[0])


class MLP(nnx.Module):
    """Dense layers ``dims[0] -> ... -> dims[-1]`` with an activation between (none after the last). Hidden layers
    return ``act_dtype``, the last float32 (distributions and rewards are float32)."""

    def __init__(self, dims, act: str, *, dtype=jnp.float32, act_dtype=jnp.float32, rngs: nnx.Rngs):
        n = len(dims) - 1
        self.layers = nnx.List([linear(a, b, dtype=dtype, out_dtype=act_dtype if i < n - 1 else jnp.float32,
                                       rngs=rngs) for i, (a, b) in enumerate(zip(dims[:-1], dims[1:]))])
        self.act = act

    def __call__(self, x):
        """``x`` (..., dims[0]), or a tuple of parts whose last axes concatenate to it (see linear_on_parts)."""
        for i, layer in enumerate(self.layers):
            x = linear_on_parts(layer, x) if isinstance(x, tuple) else layer(x)
            if i < len(self.layers) - 1:
                x = ACTS[self.act](x)
        return x


class ConvEncoder(nnx.Module):
    """(..., H, W, C) images -> (..., embed) flattened float32 conv features, computed in ``dtype``."""

    def __init__(self, in_channels: int, cfg: EncoderConfig, *, dtype=jnp.float32, rngs: nnx.Rngs):
        chans = (in_channels,) + tuple(cfg.channels)
        self.convs = nnx.List([
            nnx.Conv(a, b, (k, k), strides=(cfg.stride, cfg.stride), padding="VALID", dtype=dtype,
                     kernel_init=lecun_normal, rngs=rngs)
            for a, b, k in zip(chans[:-1], chans[1:], cfg.kernels)
        ])
        self.act = cfg.act
        self.stride = cfg.stride

    def __call__(self, images):
        def run(x):
            for layer in self.convs:
                x = ACTS[self.act](conv(layer, x, self.stride))
            return x.reshape(x.shape[0], -1).astype(jnp.float32)

        return _flat_apply(run, images, 3)


def _library_layer(cpu: bool | None) -> bool:
    """Whether to call the flax layer itself: everywhere but the CPU backend (``cpu`` forces the choice)."""
    return not (jax.default_backend() == "cpu" if cpu is None else cpu)


# Input channels (after space-to-depth) from which _patch_conv multiplies tap by tap instead of through one
# patches matrix. Forward + backward over 2,500 frames on a 2-core AMD Zen 3: 31x31x32 -> 64 (128 channels per
# tap) 2.42 -> 2.10 s, 14x14x64 -> 128 1.04 -> 0.88 s; but 64x64x3 -> 32 (12 per tap) 1.37 -> 1.76 s.
PER_TAP_CHANNELS = 64


def _patch_conv(x, kernel, stride: int):
    """VALID correlation (NHWC x HWIO) as unit-stride slices + one matmul (im2col), or one matmul per slice from
    ``PER_TAP_CHANNELS`` input channels. Why: XLA's CPU backend computes
    convolution gradients 2-50x slower than this form (e.g. 87 s against 2.7 s for a 13x13x64 -> 128 layer's
    forward + backward over 2,500 frames), while cuDNN on a GPU is faster than it. A strided convolution first
    folds each stride x stride block of pixels into channels (space-to-depth), which turns it into a stride-1 one
    with ceil(k / stride)^2 taps: fewer, contiguous slices than k^2 strided ones."""
    k = kernel.shape[0]
    oh, ow = (x.shape[1] - k) // stride + 1, (x.shape[2] - k) // stride + 1
    if stride > 1:
        s, J = stride, -(-k // stride)
        H, W = s * (oh + J - 1), s * (ow + J - 1)  # the rows/columns the taps read, zero-padded to whole blocks
        x = x[:, :H, :W]
        x = jnp.pad(x, ((0, 0), (0, H - x.shape[1]), (0, W - x.shape[2]), (0, 0)))
        n, c = x.shape[0], x.shape[-1]
        x = x.reshape(n, H // s, s, W // s, s, c).transpose(0, 1, 3, 2, 4, 5).reshape(n, H // s, W // s, s * s * c)
        kernel = jnp.pad(kernel, ((0, J * s - k), (0, J * s - k), (0, 0), (0, 0)))
        kernel = kernel.reshape(J, s, J, s, c, kernel.shape[-1]).transpose(0, 2, 1, 3, 4, 5)
        k = J
    cols = [x[:, dy: dy + oh, dx: dx + ow] for dy in range(k) for dx in range(k)]
    if x.shape[-1] >= PER_TAP_CHANNELS:  # one matmul per tap, summed: no patches tensor (k * k times the input)
        return sum(c @ w for c, w in zip(cols, kernel.reshape(k * k, -1, kernel.shape[-1])))
    return jnp.concatenate(cols, -1) @ kernel.reshape(-1, kernel.shape[-1])


def conv(layer: nnx.Conv, x, stride: int, cpu: bool | None = None):
    """``layer(x)`` (VALID, ``stride``); on the CPU backend through :func:`_patch_conv` (same parameters)."""
    if _library_layer(cpu):
        return layer(x)
    dt = layer.dtype or x.dtype
    return _patch_conv(x.astype(dt), layer.kernel[...].astype(dt), stride) + layer.bias[...].astype(dt)


@jax.custom_vjp
def _shift_sum(z):
    """y (N, h + J - 1, w + J - 1, C) with y[q, p] = sum_ab z[q - J + 1 + a, p - J + 1 + b, a, b] for z (N, h, w, J, J,
    C), zero outside, summed in float32 as a library convolution accumulates (summed in bfloat16, the TSSM's loss
    after 20 bfloat16 updates on an H100 was 3,499 against the library layer's 3,443; now 3,458). The gradient is
    written out because XLA would otherwise scatter into J x J zero tensors of z's padded size (tens of GB at a
    decoder's size); it is J x J slices of the output gradient (im2col)."""
    J = z.shape[3]
    # each tap padded into place (not z padded once and sliced: XLA materialised that padded copy of z, the
    # largest tensor of the layer, 8 % of a CPU RSSM update); the same sums in the same order
    return sum(jnp.pad(z[:, :, :, a, b].astype(jnp.float32), ((0, 0), (J - 1 - a, a), (J - 1 - b, b), (0, 0)))
               for a in range(J) for b in range(J))


def _shift_sum_fwd(z):
    return _shift_sum(z), (z.shape, jnp.zeros((), z.dtype))  # (a dtype is no valid residual; a scalar of it is)


def _window_taps(g, J: int, h: int, w: int) -> list:
    """The h x w windows of g that _shift_sum's J x J taps were added into, in the order summed."""
    return [g[:, J - 1 - a: J - 1 - a + h, J - 1 - b: J - 1 - b + w] for a in range(J) for b in range(J)]


def _shift_sum_bwd(res, g):
    shape, dtype = res[0], res[1].dtype
    _, h, w, J = shape[:4]
    return (jnp.concatenate(_window_taps(g, J, h, w), -1).reshape(shape).astype(dtype),)  # see _col2im_bwd


_shift_sum.defvjp(_shift_sum_fwd, _shift_sum_bwd)


def _matmul_shift_sum(x, w, s: int, k: int):
    """``_shift_sum`` of ``x @ w``, the phases of a k x k, stride-s transposed convolution. w's columns are either
    the J x J taps of every phase in the order summed (k a multiple of s), or only the k x k real taps, the
    zero taps inserted after the matmul (which then covers 25 of 36 taps for k5, s2)."""
    J, p = -(-k // s), -(-k // s) * s - k
    n, h, wd = x.shape[:3]
    z = x @ w
    if p:
        z = jnp.pad(z.reshape(n, h, wd, k, k, -1), ((0, 0),) * 3 + ((0, p), (0, p), (0, 0)))
        z = z.reshape(n, h, wd, J, s, J, s, -1)[:, :, :, ::-1, :, ::-1].transpose(0, 1, 2, 3, 5, 4, 6, 7)
    return _shift_sum(z.reshape(n, h, wd, J, J, -1))


# The same with the gradient written as two 2-D matmuls over the output gradient's taps (those w's columns hold)
# in one matrix. Why (CPU): through _shift_sum's gradient XLA also transposed those taps for the kernel's gradient
# and, for k5, cut the zero taps out again; one matmul per tap re-read the input once per tap in thin matmuls
# (RSSM decoder forward + backward over 2,500 frames 1.62-1.97 s through _shift_sum's gradient, 1.34-1.40 s this
# way; 2-core Zen 5, docs/benchmarks.md).
_col2im = jax.custom_vjp(_matmul_shift_sum, nondiff_argnums=(2, 3))


def _col2im_fwd(x, w, s, k):
    return _matmul_shift_sum(x, w, s, k), (x, w)


def _col2im_bwd(s, k, res, g):
    x, w = res
    n, h, wd, cin = x.shape
    J = -(-k // s)
    if J * s > k:  # real tap (u, v) is phase (u % s, v % s) of tap (u // s, v // s) (see _matmul_shift_sum)
        phases = g.reshape(g.shape[:3] + (s, s, -1))
        taps = [phases[:, u // s: u // s + h, v // s: v // s + wd, u % s, v % s] for u in range(k) for v in range(k)]
    else:
        taps = _window_taps(g, J, h, wd)
    # (pixels, w's columns); concatenated, not stacked: XLA's CPU backend ran the stack (a concatenate along a new
    # axis) ~4x slower (RSSM 13 -> 30 layer 121 -> 29 ms per update; decoder forward + backward 1.40, 1.46 ->
    # 1.30, 1.23 s)
    t = jnp.concatenate(taps, -1).reshape(-1, w.shape[1]).astype(x.dtype)
    dx = jnp.dot(t, w.T, preferred_element_type=jnp.float32).reshape(x.shape)
    dw = jnp.dot(x.reshape(-1, cin).T, t, preferred_element_type=jnp.float32)
    return dx.astype(x.dtype), dw.astype(w.dtype)


_col2im.defvjp(_col2im_fwd, _col2im_bwd)


def conv_transpose(layer: nnx.ConvTranspose, x, stride: int, library: bool = False):
    """``layer(x)`` (VALID, ``stride``) as one stride-1 convolution whose output channels are the stride x stride
    output phases, interleaved afterwards (sub-pixel form; equal up to rounding), run as col2im
    (:func:`_subpixel`); ``library``: the flax layer itself. Why on every backend: on a 2-core AMD EPYC its
    forward + backward beat im2col on every decoder layer (TSSM decoder over 2,500 frames 14.6 -> 12.1 s), and on
    an H100 cuDNN runs the library layer as an input-dilated convolution (zeros between the input pixels):
    training went from 28.2 to 55.1 updates/s (TSSM, bfloat16), 11.0 to 38.3 (TSSM, float32) and 34.1 to 60.6
    (RSSM, bfloat16; docs/benchmarks.md). The parameters are the layer's own, so checkpoints and counts do not
    change."""
    if library:
        return layer(x)
    dt = layer.dtype or x.dtype
    x, flip = x.astype(dt), layer.kernel[...].astype(dt)[::-1, ::-1]
    return _subpixel(x, flip, stride) + layer.bias[...].astype(dt)


def _subpixel(x, flip, stride: int):
    """The bias-free transposed convolution of ``x`` with the flipped kernel ``flip``, phase by phase, as col2im:
    one matmul per input pixel gives every tap's contribution, J x J shifted adds (:func:`_shift_sum`) sum them
    into the phases. No padded patches in the matmul, whose gradient then needs no scatter back into overlapping
    patches."""
    k, _, cin, cout = flip.shape
    n, h, w = x.shape[:3]
    s, J = stride, -(-k // stride)  # taps per phase and axis
    # out[s*q + r] = sum_j x[q - j] * flip(kernel)[r + s*j]: the matmul gives x[q] * flip(kernel)[r + s*j] for
    # every tap j (in reverse order, as _shift_sum sums them) and phase r
    if J * s > k:  # the matmul over the real taps only (TSSM's k5 layer 4.1 -> 3.2 s; 11 of 36 taps are zero)
        wm = flip.transpose(2, 0, 1, 3).reshape(cin, k * k * cout)
    else:  # the kernel rearranged so that the matmul writes the taps in the order summed (no copy of them)
        wm = flip.reshape(J, s, J, s, cin, cout)[::-1, :, ::-1].transpose(4, 0, 2, 1, 3, 5)
        wm = wm.reshape(cin, J * J * s * s * cout)
    y = (_matmul_shift_sum if _library_layer(None) else _col2im)(x, wm, s, k)
    qh, qw = y.shape[1:3]
    y = y.reshape(n, qh, qw, s, s, cout).transpose(0, 1, 3, 2, 4, 5).reshape(n, qh * s, qw * s, cout)
    return y[:, : (h - 1) * s + k, : (w - 1) * s + k]


class ConvDecoder(nnx.Module):
    """(..., features) -> (..., H, W, C) float32 image means: dense to a 1x1 map, then transposed convs, computed
    in ``dtype``."""

    def __init__(self, in_dim: int, out_channels: int, cfg: DecoderConfig, *, dtype=jnp.float32,
                 rngs: nnx.Rngs):
        self.dense = linear(in_dim, cfg.embed, dtype=dtype, rngs=rngs)
        chans = (cfg.embed,) + tuple(cfg.channels) + (out_channels,)
        self.deconvs = nnx.List([
            nnx.ConvTranspose(a, b, (k, k), strides=(cfg.stride, cfg.stride), padding="VALID", dtype=dtype,
                              kernel_init=lecun_normal, rngs=rngs)
            for a, b, k in zip(chans[:-1], chans[1:], cfg.kernels)
        ])
        self.act = cfg.act
        self.stride = cfg.stride

    def __call__(self, features):
        last = len(self.deconvs) - 1

        def run(x, idx):
            for i in idx:
                x = conv_transpose(self.deconvs[i], x, self.stride)
                if i < last:
                    x = ACTS[self.act](x)
            return x

        def head(x):
            y = self.head(x)
            return ACTS[self.act](y) if last > 0 else y

        # The head (one matmul) runs on the whole batch, where its matmul is efficient; the rest, whose patches
        # are large, in pieces on the CPU.
        x = _flat_apply(head, features, 1)
        return _flat_apply(lambda x: run(x, range(1, last + 1)).astype(jnp.float32), x, 3, pieces=True)

    def head(self, x):
        """(N, features) -> (N, k, k, C): the dense layer, then the first deconv, before its activation. Both
        anchors put no activation between the two, and that deconv's input is a 1x1 map (out[a] = e . flip(K)[a]),
        so together they are one linear map: one matmul with the composed (features, k * k * C) kernel instead of
        two through the embedding (per frame RSSM 3.5 M -> 0.74 M multiply-adds, TSSM 8.3 M -> 3.0 M). The
        parameters stay the two layers' own, so checkpoints and counts do not change."""
        d0 = self.deconvs[0]
        k, _, e, c = d0.kernel.shape
        dt = d0.dtype or x.dtype
        f = d0.kernel[...][::-1, ::-1].transpose(2, 0, 1, 3).reshape(e, k * k * c)
        w = self.dense.kernel[...] @ f
        b = self.dense.bias[...] @ f + jnp.tile(d0.bias[...], k * k)
        y = jnp.dot(x.astype(dt), w.astype(dt), preferred_element_type=jnp.float32) + b
        return y.astype(dt).reshape(-1, k, k, c)


class GRUCell(nnx.Module):
    """GRU with separate input and hidden biases (PyTorch's layout, which Table 3.1's 241,200 counts)."""

    def __init__(self, in_dim: int, hidden: int, *, dtype=jnp.float32, rngs: nnx.Rngs):
        self.ih = linear(in_dim, 3 * hidden, dtype=dtype, rngs=rngs)
        self.hh = linear(hidden, 3 * hidden, dtype=dtype, kernel_init=nnx.initializers.orthogonal(), rngs=rngs)

    def __call__(self, x, h, hh=None):
        """``hh``: ``self.hh(h)`` if already computed (it broadcasts: one shared state, many inputs)."""
        xr, xz, xn = jnp.split(self.ih(x), 3, axis=-1)
        hr, hz, hn = jnp.split(self.hh(h) if hh is None else hh, 3, axis=-1)
        r = jax.nn.sigmoid(xr + hr)
        z = jax.nn.sigmoid(xz + hz)
        n = jnp.tanh(xn + r * hn)
        return (1.0 - z) * n + z * h


def count_params(module: nnx.Module) -> int:
    """Number of trainable scalars in ``module`` (works on abstract modules from ``nnx.eval_shape``)."""
    return int(sum(x.size for x in jax.tree.leaves(nnx.state(module, nnx.Param))))


def cast_to_compute_dtype(model: nnx.Module) -> None:
    """Store, in place, every dense and convolution layer's kernel and bias in that layer's compute dtype. Each
    layer casts them to it anyway, so what it computes does not change; what changes is where the cast runs. Not
    so where a kernel is read raw (ConvDecoder.head composes two; the RSSM posterior's first layer multiplies in
    float32): those see rounded weights, so the planner keeps the loaded model for observing and decoding. Why:
    XLA sinks the casts of loop-invariant float32 weights into a loop (CEM's iterations) and repeats them on every
    trip. For inference copies only: training keeps float32 parameters."""
    for _, m in nnx.iter_graph(model):
        if isinstance(m, (nnx.Linear, nnx.Conv, nnx.ConvTranspose)) and m.dtype is not None:
            for p in (m.kernel, m.bias):
                if p is not None:
                    p.set_value(p[...].astype(m.dtype))
