"""LIBERO-Plus sensor-noise corruptions (mjx_envs/corruptions.py): identity, determinism, severity,
references (scipy Gaussian / zoom, ImageMagick motion-blur formula) and per-world vmap routing.

Two compiled functions are shared by the whole file (CPU compile time dominates): ``corrupt`` under
jit (unbatched -> real ``lax.switch``) and ``corrupt_batch`` under jit on batches of 10 64x64 images.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_envs import corruptions as C

S = 64  # test image size; tables are scaled by S / 256
B = 10  # batch size of every corrupt_batch call (one compile)


def _texture(size=S, seed=0):
    """Checkerboard (R), vertical sinusoid (G), uniform noise (B): uint8 [size, size, 3]."""
    rr, cc = np.mgrid[0:size, 0:size]
    rng = np.random.default_rng(seed)
    return np.stack([(rr // 4 + cc // 4) % 2 * 200 + 20, np.sin(rr / 3.0) * 60 + 120,
                     rng.integers(0, 256, (size, size))], -1).astype(np.uint8)


IMG = _texture()
_one = jax.jit(C.corrupt)
_batch = jax.jit(C.corrupt_batch)


def one(nid, seed=0, img=IMG):
    return np.asarray(_one(img, np.int32(nid), jax.random.key(seed)))


def batch(ids, seeds=None, imgs=None):
    ids = np.asarray(ids, np.int32)
    assert ids.shape == (B,)
    seeds = [0] * B if seeds is None else seeds
    imgs = np.stack([IMG] * B) if imgs is None else imgs
    keys = jnp.stack([jax.random.key(s) for s in seeds])
    return np.asarray(_batch(imgs, ids, keys))


def mad(a, b=IMG):
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).mean())


@pytest.fixture(scope="module")
def levels():
    """{kind index: uint8 [10, S, S, 3]} all 10 levels of each kind, key 0."""
    return {k: batch(np.arange(10 * k + 1, 10 * k + 11)) for k in range(5)}


# ---- parameters ----------------------------------------------------------------------------------

def test_noise_params_table():
    assert C.noise_params(0)["kind"] == "none"
    assert C.noise_params(1) == {"id": 1, "kind": "motion_blur", "level": 1, "radius": 5, "sigma": 2,
                                 "angle_range": (-45.0, 45.0)}
    assert C.noise_params(10)["radius"] == 35 and C.noise_params(10)["sigma"] == 20
    assert C.noise_params(11)["sigma"] == 1 and C.noise_params(20)["sigma"] == 10
    z = C.noise_params(21)["zoom_factors"]
    assert len(z) == 12 and z[0] == 1.0 and abs(z[-1] - 1.11) < 1e-9  # np.arange(1, 1.11, .01)
    assert len(C.noise_params(27)["zoom_factors"]) == 41
    assert abs(C.noise_params(30)["zoom_factors"][-1] - 1.54) < 1e-9
    assert (C.noise_params(31)["strength"], C.noise_params(31)["wibble_decay"]) == (0.5, 3)
    assert (C.noise_params(40)["strength"], C.noise_params(40)["wibble_decay"]) == (5.0, 1.3)
    g = C.noise_params(41)
    assert (g["sigma"], g["max_delta"], g["iterations"]) == (0.5, 1, 3)
    g = C.noise_params(50)
    assert (g["sigma"], g["max_delta"], g["iterations"]) == (2.5, 5, 1)
    assert [C.noise_params(i)["kind"] for i in (1, 11, 21, 31, 41)] == list(C.NOISE_KINDS)
    assert C.noise_params(np.int64(12))["sigma"] == 2


@pytest.mark.parametrize("bad", [51, -1, 100])
def test_noise_params_range(bad):
    with pytest.raises(ValueError, match="0..50"):
        C.noise_params(bad)


@pytest.mark.parametrize("bad", [1.0, "3", None, True])
def test_noise_params_type(bad):
    with pytest.raises(TypeError, match="int"):
        C.noise_params(bad)


# ---- basic behaviour -----------------------------------------------------------------------------

def test_identity_and_every_id_changes(levels):
    out0 = one(0)
    assert out0.dtype == np.uint8 and out0.shape == IMG.shape
    np.testing.assert_array_equal(out0, IMG)
    np.testing.assert_array_equal(batch([0] * B, seeds=range(B))[3], IMG)
    for k, outs in levels.items():
        assert outs.dtype == np.uint8 and outs.shape == (10,) + IMG.shape
        for lv in range(10):
            assert mad(outs[lv]) > 0.1, (C.NOISE_KINDS[k], lv + 1)


def test_deterministic_per_key():
    for nid in (5, 15, 25, 35, 45):
        np.testing.assert_array_equal(one(nid, 7), one(nid, 7))
    for nid in (5, 35, 45):  # random kinds: motion angle, fog fractal, glass offsets
        assert mad(one(nid, 1), one(nid, 2)) > 0.5, nid
    for nid in (15, 25):  # deterministic kinds ignore the key
        np.testing.assert_array_equal(one(nid, 1), one(nid, 2))


def test_batch_routing_matches_per_image():
    """World i of a mixed batch gets its own id and key (vmap-of-switch == per-image switch)."""
    ids = [0, 3, 17, 22, 39, 44, 50, 10, 31, 0]
    imgs = np.stack([_texture(seed=i) for i in range(B)])
    out = batch(ids, seeds=range(B), imgs=imgs)
    for i, nid in enumerate(ids):
        ref = one(nid, i, img=imgs[i])
        assert np.abs(out[i].astype(int) - ref).max() <= 1, (i, nid)  # vmap vs. unbatched rounding
        assert mad(out[i], ref) < 0.01, (i, nid)
    np.testing.assert_array_equal(out[0], imgs[0])


# ---- severity ------------------------------------------------------------------------------------

def _spearman(x):
    r = np.argsort(np.argsort(x))
    return float(np.corrcoef(r, np.arange(len(x)))[0, 1])


def test_severity_grows(levels):
    m = {k: np.array([mad(o) for o in levels[k]]) for k in levels}
    assert np.all(np.diff(m[1]) > 0), m[1]  # gaussian: strictly monotone
    hf = [np.abs(np.diff(o.astype(float), axis=0)).mean() for o in levels[1]]
    assert np.all(np.diff(hf) < 0), hf  # ... and high frequencies fall
    assert np.all(np.diff(m[0]) > 0), m[0]  # motion (key 0): monotone here
    assert np.all(np.diff(m[3]) > 0), m[3]  # fog (key 0): monotone here
    # zoom (level 7 = 41 dense zooms to 1.40 vs level 8 = 24 to 1.46) and glass (iterations fall
    # 3 -> 2 -> 1 while sigma/delta grow) are not monotone level by level, only in trend:
    for k in (2, 4):
        assert m[k][-1] > m[k][0] and _spearman(m[k]) > 0.8, (C.NOISE_KINDS[k], m[k])


# ---- references ----------------------------------------------------------------------------------

def test_gaussian_matches_scipy(levels):
    ndimage = pytest.importorskip("scipy.ndimage")
    for lv in range(10):  # through corrupt: sigma = (lv + 1) * S / 256
        sigma = (lv + 1) * S / 256
        ref = ndimage.gaussian_filter(IMG / 255.0, sigma=(sigma, sigma, 0), mode="nearest", truncate=4.0)
        ref = (np.clip(ref, 0, 1) * 255).astype(np.uint8)
        assert np.abs(levels[1][lv].astype(int) - ref).max() <= 1, lv
    x = IMG[:32, :32].astype(np.float32) / 255.0  # the helper at full sigmas 1..10 (radius > size)
    blur = jax.jit(lambda x, s: C._gauss_blur(x, s, 40))
    for sigma in range(1, 11):
        ref = ndimage.gaussian_filter(x.astype(np.float64), sigma=(sigma, sigma, 0), mode="nearest", truncate=4.0)
        np.testing.assert_allclose(np.asarray(blur(x, jnp.float32(sigma))), ref, atol=2e-6)


def test_zoom_matches_scipy(levels):
    ndimage = pytest.importorskip("scipy.ndimage")
    x = IMG / 255.0
    for lv in (0, 4, 6, 9):
        out = np.zeros_like(x)
        for z in C.noise_params(21 + lv)["zoom_factors"]:  # ImageNet-C clipped_zoom
            ch = int(np.ceil(S / z))
            top = (S - ch) // 2
            zi = ndimage.zoom(x[top:top + ch, top:top + ch], (z, z, 1), order=1)
            t = (zi.shape[0] - S) // 2
            out += zi[t:t + S, t:t + S]
        ref = (np.clip((x + out) / (len(C.noise_params(21 + lv)["zoom_factors"]) + 1), 0, 1) * 255)
        assert np.abs(levels[2][lv].astype(int) - ref.astype(np.uint8)).max() <= 1, lv


def test_motion_blur_matches_imagemagick_formula(levels):
    """ImageMagick MotionBlurImage: one-sided Gaussian line of 2*ceil(r)+1 taps, edge pixels."""
    a = math.radians(float(jax.random.uniform(jax.random.key(0), (), minval=-45.0, maxval=45.0)))
    x = IMG.astype(np.float64)
    for lv in (0, 9):
        r, s = (v * S / 256 for v in C._MOTION[lv])
        n = 2 * math.ceil(r) + 1
        k = np.exp(-np.arange(n) ** 2 / (2 * s * s))
        k /= k.sum()
        rr, cc = np.mgrid[0:S, 0:S]
        ref = np.zeros_like(x)
        for i in range(n):
            dr, dc = math.ceil(i * math.sin(a) - 0.5), math.ceil(i * math.cos(a) - 0.5)
            ref += k[i] * x[np.clip(rr + dr, 0, S - 1), np.clip(cc + dc, 0, S - 1)]
        ref = np.round(ref)
        assert np.abs(levels[0][lv].astype(int) - ref).max() <= 1, lv


def test_fog_and_glass_properties(levels):
    # fog: contrast falls towards the fog (max_val / (max_val + s) scaling), mean brightness stays high
    assert levels[3][9].astype(float).std() < IMG.astype(float).std()
    frac = np.asarray(jax.jit(lambda k: C._plasma_fractal(k, 2.0))(jax.random.key(0)))
    assert frac.shape == (256, 256) and frac.min() == 0.0 and frac.max() == 1.0
    # glass: a local shuffle keeps the colour histogram roughly (blur aside): mean preserved
    for lv in range(10):
        assert abs(levels[4][lv].astype(float).mean() - IMG.astype(float).mean()) < 3.0, lv
