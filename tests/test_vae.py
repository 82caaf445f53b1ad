"""Wan2.1 VAE (forewam_jax/vae.py): shapes, causality, chunked-streaming equivalence, key layout."""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from forewam_jax import vae
from forewam_jax.config import VAEConfig

TINY = VAEConfig(dim=8, dim_mult=(1, 2, 2, 2), num_res_blocks=1)
B, H, W = 2, 16, 32
TSV = Path(__file__).resolve().parents[2] / "shared/docs/wan_keys/vae_keys.tsv"

# XLA CPU compile time dominates this file; skip LLVM's expensive passes for these jits only.
_FAST = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
_encode = jax.jit(vae.encode, static_argnums=1, static_argnames="dtype", compiler_options=_FAST)
_decode = jax.jit(vae.decode, static_argnums=1, static_argnames="dtype", compiler_options=_FAST)
_init = jax.jit(vae.init_vae_params, static_argnums=0, compiler_options=_FAST)
# Test data comes from numpy: each jax.random shape costs seconds of CPU compile.
_RNG = np.random.default_rng(0)


def _normal(shape):
    return _RNG.standard_normal(shape).astype(np.float32)


@pytest.fixture(scope="module")
def params():
    return _init(TINY, jax.random.key(0))


@pytest.fixture(scope="module")
def video():
    return jnp.asarray(_RNG.uniform(-1.0, 1.0, (B, 9, H, W, 3)).astype(np.float32))


@pytest.fixture(scope="module")
def z9(params, video):
    return _encode(params, TINY, video)


@pytest.fixture(scope="module")
def x9(params, z9):
    return _decode(params, TINY, z9)


def _maxdiff(a, b):
    return float(np.max(np.abs(np.asarray(a, np.float32) - np.asarray(b, np.float32))))


# ------------------------------------------------------------------------------------------------
# Shapes and causality of the whole-clip implementation
# ------------------------------------------------------------------------------------------------

def test_shapes(params, video, z9, x9):
    z1 = _encode(params, TINY, video[:, :1])
    assert z1.shape == (B, 1, H // 8, W // 8, 16)
    assert z9.shape == (B, 3, H // 8, W // 8, 16)
    assert vae.latent_shape(TINY, video.shape) == z9.shape
    assert x9.shape == video.shape and x9.dtype == jnp.float32
    assert float(np.max(np.abs(x9))) <= 1.0
    assert bool(np.all(np.isfinite(z9)))


def test_first_frame_alone_equals_latent_0(params, video, z9):
    z1 = _encode(params, TINY, video[:, :1])
    assert _maxdiff(z1[:, 0], z9[:, 0]) < 1e-5


def test_first_latent_alone_decodes_to_frame_0(params, z9, x9):
    x1 = _decode(params, TINY, z9[:, :1])
    assert x1.shape == (B, 1, H, W, 3)
    assert _maxdiff(x1[:, 0], x9[:, 0]) < 1e-5


@pytest.mark.parametrize("k", [0, 1])
def test_encode_causal(params, video, z9, k):
    # Latent frame j depends only on video frames <= 4j: perturb frames > 4k.
    pert = np.array(video)
    pert[:, 4 * k + 1:] += 0.5 * _normal(pert[:, 4 * k + 1:].shape)
    zp = _encode(params, TINY, pert)
    assert _maxdiff(zp[:, :k + 1], z9[:, :k + 1]) < 1e-6
    for j in range(k + 1, 3):
        assert _maxdiff(zp[:, j], z9[:, j]) > 1e-3


@pytest.mark.parametrize("k", [0, 1])
def test_decode_causal(params, z9, x9, k):
    # Output frames <= 4k depend only on latent frames <= k.
    zp = np.array(z9)
    zp[:, k + 1:] += _normal(zp[:, k + 1:].shape)
    xp = _decode(params, TINY, zp)
    assert _maxdiff(xp[:, :4 * k + 1], x9[:, :4 * k + 1]) < 1e-6
    assert _maxdiff(xp[:, 4 * k + 1:], x9[:, 4 * k + 1:]) > 1e-3


def test_bfloat16_compute(params, video, z9):
    zb = _encode(params, TINY, video[:, :1], dtype=jnp.bfloat16)
    assert zb.dtype == jnp.float32 and zb.shape == (B, 1, H // 8, W // 8, 16)
    scale = float(np.max(np.abs(z9[:, 0])))
    assert _maxdiff(zb[:, 0], z9[:, 0]) < 0.1 * scale


# ------------------------------------------------------------------------------------------------
# Independent streaming reference (WAN_SPEC.md §3.6, chunked feature-cache formulation).
# Only vae.conv3d / vae.conv2d (one plain VALID conv layer + bias) are reused from vae.py.
# ------------------------------------------------------------------------------------------------

CACHE_T = 2


def _ref_rms(x, gamma):
    n = jnp.linalg.norm(x, axis=-1, keepdims=True)
    return x / jnp.maximum(n, 1e-12) * math.sqrt(x.shape[-1]) * gamma


def _zeros_frames(x, n):
    return jnp.zeros((x.shape[0], n, *x.shape[2:]), x.dtype)


def _spatial_pad(x, ph, pw):
    return jnp.pad(x, ((0, 0), (0, 0), (ph, ph), (pw, pw), (0, 0)))


def _per_frame(fn, x):
    b, t = x.shape[:2]
    y = fn(x.reshape(b * t, *x.shape[2:]))
    return y.reshape(b, t, *y.shape[1:])


class _Stream:
    """Chunk-by-chunk encoder/decoder; `cache` maps a layer name to its carried state."""

    def __init__(self):
        self.cache: dict[str, object] = {}

    # -- CausalConv3d with a cache of the last CACHE_T input frames
    def cconv(self, x, p, name, cache_override=None):
        kt, kh, kw = p["kernel"].shape[:3]
        if kt > 1:
            prev = cache_override if cache_override is not None else self.cache.get(name)
            hist = x[:, :0] if prev is None else prev
            ctx = hist[:, max(hist.shape[1] - (kt - 1), 0):]
            x_in = jnp.concatenate([_zeros_frames(x, kt - 1 - ctx.shape[1]), ctx, x], axis=1)
            if cache_override is None:
                self.cache[name] = jnp.concatenate([hist, x], axis=1)[:, -CACHE_T:]
        else:
            x_in = x
        return vae.conv3d(_spatial_pad(x_in, (kh - 1) // 2, (kw - 1) // 2), p)

    def res(self, x, p, name):
        r = p["residual"]
        h = self.cconv(jax.nn.silu(_ref_rms(x, r["0"]["gamma"])), r["2"], name + ".residual.2")
        h = self.cconv(jax.nn.silu(_ref_rms(h, r["3"]["gamma"])), r["6"], name + ".residual.6")
        sc = self.cconv(x, p["shortcut"], name + ".shortcut") if "shortcut" in p else x
        return h + sc

    @staticmethod
    def attn(x, p):
        b, t, hh, ww, c = x.shape
        h = _ref_rms(x, p["norm"]["gamma"]).reshape(b * t, hh * ww, c)
        qkv = jnp.einsum("nlc,cd->nld", h, p["to_qkv"]["kernel"][0, 0]) + p["to_qkv"]["bias"]
        q, k, v = qkv[..., :c], qkv[..., c:2 * c], qkv[..., 2 * c:]
        a = jax.nn.softmax(jnp.einsum("nqc,nkc->nqk", q, k) / math.sqrt(c), axis=-1)
        o = jnp.einsum("nqk,nkc->nqc", a, v)
        o = jnp.einsum("nlc,cd->nld", o, p["proj"]["kernel"][0, 0]) + p["proj"]["bias"]
        return x + o.reshape(x.shape)

    def middle(self, x, p, name):
        x = self.res(x, p["0"], name + ".0")
        x = self.attn(x, p["1"])
        return self.res(x, p["2"], name + ".2")

    def down(self, x, p, name):
        conv = p["resample"]["1"]
        x = _per_frame(lambda f: vae.conv2d(jnp.pad(f, ((0, 0), (0, 1), (0, 1), (0, 0))), conv,
                                            stride=(2, 2)), x)
        if "time_conv" not in p:
            return x
        if name not in self.cache:  # first chunk: time_conv skipped
            self.cache[name] = x
            return x
        x_in = jnp.concatenate([self.cache[name][:, -1:], x], axis=1)
        self.cache[name] = x[:, -1:]
        return vae.conv3d(x_in, p["time_conv"], stride=(2, 1, 1))

    def up(self, x, p, name):
        if "time_conv" in p:
            state = self.cache.get(name)
            if state is None:  # first chunk: time_conv skipped, mark 'Rep'
                self.cache[name] = "Rep"
            else:
                rep = isinstance(state, str)
                hist = x[:, :0] if rep else state
                # time_conv sees zero padding after 'Rep', the cached frames afterwards
                y = self.cconv(x, p["time_conv"], name, cache_override=hist)
                front = _zeros_frames(x, 1) if rep else state
                self.cache[name] = jnp.concatenate([front, x], axis=1)[:, -CACHE_T:]
                b, t, hh, ww, c2 = y.shape
                c = c2 // 2
                frames = [y[:, i, ..., s * c:(s + 1) * c] for i in range(t) for s in range(2)]
                x = jnp.stack(frames, axis=1)
        conv = p["resample"]["1"]
        return _per_frame(
            lambda f: vae.conv2d(jnp.repeat(jnp.repeat(f, 2, 1), 2, 2), conv,
                                 padding=((1, 1), (1, 1))), x)

    def encoder_chunk(self, params, x):
        e = params["encoder"]
        x = self.cconv(x, e["conv1"], "encoder.conv1")
        for i in sorted(e["downsamples"], key=int):
            m, name = e["downsamples"][i], f"encoder.downsamples.{i}"
            x = self.res(x, m, name) if "residual" in m else self.down(x, m, name)
        x = self.middle(x, e["middle"], "encoder.middle")
        x = self.cconv(jax.nn.silu(_ref_rms(x, e["head"]["0"]["gamma"])), e["head"]["2"],
                       "encoder.head.2")
        return self.cconv(x, params["conv1"], "conv1")

    def decoder_chunk(self, params, z):
        d = params["decoder"]
        x = self.cconv(z, params["conv2"], "conv2")
        x = self.cconv(x, d["conv1"], "decoder.conv1")
        x = self.middle(x, d["middle"], "decoder.middle")
        for i in sorted(d["upsamples"], key=int):
            m, name = d["upsamples"][i], f"decoder.upsamples.{i}"
            x = self.res(x, m, name) if "residual" in m else self.up(x, m, name)
        x = self.cconv(jax.nn.silu(_ref_rms(x, d["head"]["0"]["gamma"])), d["head"]["2"],
                       "decoder.head.2")
        return jnp.clip(x, -1.0, 1.0)


_MEAN = jnp.asarray(vae.LATENT_MEAN)
_STD = jnp.asarray(vae.LATENT_STD)


# jit: one compile for the whole chunk loop (unrolled at trace time, still chunk by chunk).
@jax.jit(static_argnums=1, compiler_options=_FAST)
def stream_encode(params, cfg, video):
    """Frame 0 alone, then chunks of 4 frames; one latent frame per call."""
    s, outs = _Stream(), []
    chunks = [video[:, :1]] + [video[:, i:i + 4] for i in range(1, video.shape[1], 4)]
    for c in chunks:
        out = s.encoder_chunk(params, c)
        assert out.shape[1] == 1
        outs.append(out)
    mu = jnp.concatenate(outs, axis=1)[..., :cfg.z_dim]
    return (mu - _MEAN) / _STD


@jax.jit(static_argnums=1, compiler_options=_FAST)
def stream_decode(params, cfg, z):
    """One latent frame per call: 1 frame out for the first, 4 for each later one."""
    s, outs = _Stream(), []
    z = z * _STD + _MEAN
    for i in range(z.shape[1]):
        out = s.decoder_chunk(params, z[:, i:i + 1])
        assert out.shape[1] == (1 if i == 0 else 4)
        outs.append(out)
    return jnp.concatenate(outs, axis=1)


def test_stream_encode_matches_whole_clip(params, video, z9):
    zs = stream_encode(params, TINY, video)
    assert zs.shape == z9.shape
    assert _maxdiff(zs, z9) < 1e-5


def test_stream_decode_matches_whole_clip(params, z9, x9):
    xs = stream_decode(params, TINY, z9)
    assert xs.shape == x9.shape
    assert _maxdiff(xs, x9) < 1e-5
    assert float(np.std(x9)) > 0.05  # not trivially clamped/constant


# ------------------------------------------------------------------------------------------------
# Release config: parameter count and checkpoint key layout
# ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def release_shapes():
    return jax.eval_shape(lambda: vae.init_vae_params(VAEConfig(), jax.random.key(0)))


def _count(tree):
    return sum(math.prod(a.shape) for a in jax.tree_util.tree_leaves(tree))


def test_release_param_count(release_shapes):
    assert len(jax.tree_util.tree_leaves(release_shapes)) == 194
    assert _count(release_shapes) == 126_892_531
    assert _count(release_shapes["encoder"]) == 53_595_872
    assert _count(release_shapes["decoder"]) == 73_295_331
    assert _count(release_shapes["conv1"]) == 1056 and _count(release_shapes["conv2"]) == 272


def _torch_to_jax_shape(key, shape):
    if key.endswith(".weight"):
        return tuple(shape[2:]) + (shape[1], shape[0])
    if key.endswith(".gamma"):
        return (shape[0],)
    return tuple(shape)


def _tsv_rows():
    if not TSV.exists():
        pytest.skip(f"{TSV} not found")
    rows = []
    for line in TSV.read_text().splitlines():
        if line.strip():
            cols = line.split("\t")
            rows.append((cols[0], tuple(int(v) for v in cols[1].strip("[] ").split(","))))
    return rows


def test_tsv_keys_map_onto_tree(release_shapes):
    rows = _tsv_rows()
    assert len(rows) == 194
    flat = {tuple(k.key for k in path): leaf
            for path, leaf in jax.tree_util.tree_flatten_with_path(release_shapes)[0]}
    seen = set()
    for key, shape in rows:
        path = vae.vae_key_to_path(key)
        assert vae.vae_path_to_key(path) == key
        assert path in flat, key
        assert flat[path].shape == _torch_to_jax_shape(key, shape), key
        seen.add(path)
    assert seen == set(flat)
    # The converter puts a torch-layout state dict exactly onto the init tree.
    fake = {k: np.broadcast_to(np.float32(0), s) for k, s in rows}
    conv = vae.params_from_torch_state_dict(fake)
    assert (jax.tree_util.tree_structure(conv) == jax.tree_util.tree_structure(release_shapes))
    for a, b in zip(jax.tree_util.tree_leaves(conv), jax.tree_util.tree_leaves(release_shapes)):
        assert a.shape == b.shape


def test_flatten_roundtrip(params):
    flat = vae.flatten_vae_params(jax.tree_util.tree_map(np.asarray, params))
    assert flat["encoder.conv1.weight"].shape == (8, 3, 3, 3, 3)
    assert flat["encoder.middle.1.norm.gamma"].shape == (16, 1, 1)
    assert flat["decoder.head.0.gamma"].shape == (8, 1, 1, 1)
    back = vae.params_from_torch_state_dict(flat)
    for a, b in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(params)):
        np.testing.assert_array_equal(a, np.asarray(b))


# ------------------------------------------------------------------------------------------------
# Argument errors
# ------------------------------------------------------------------------------------------------

def test_bad_inputs(params):
    with pytest.raises(ValueError, match=r"T=4 .*1 \+ 4\*k"):
        vae.encode(params, TINY, jnp.zeros((1, 4, 16, 16, 3)))
    with pytest.raises(ValueError, match="multiples of 8"):
        vae.encode(params, TINY, jnp.zeros((1, 1, 12, 16, 3)))
    with pytest.raises(ValueError, match=r"\[B, T, H, W, 3\]"):
        vae.encode(params, TINY, jnp.zeros((1, 1, 16, 16, 4)))
    with pytest.raises(ValueError, match=r"\[B, T, H, W, 3\]"):
        vae.encode(params, TINY, jnp.zeros((1, 16, 16, 3)))
    with pytest.raises(ValueError, match="z_dim=16"):
        vae.decode(params, TINY, jnp.zeros((1, 1, 2, 2, 8)))
    with pytest.raises(ValueError, match="temporal_downsample"):
        vae.init_vae_params(VAEConfig(dim_mult=(1, 2), temporal_downsample=(True, True)),
                            jax.random.key(0))
