"""DiT checkpoint conversion (forewam_jax/weights/dit.py): layouts, parity with diffusers, errors,
full-size key/shape check, action-DiT interpolation. Torch/diffusers are optional (parity only)."""

from __future__ import annotations

import os
from pathlib import Path
import resource
import time

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from forewam_jax.config import VideoDiTConfig, get_config
from forewam_jax.weights import (CheckpointError, convert_dit, detect_layout, diffusers_to_wan,
                                 interpolate_action_dit, resize_linear)
from forewam_jax.weights.io import write_safetensors

TSV = str(Path(__file__).resolve().parents[2] / "shared/docs/wan_keys/dit_1p3b_keys.tsv")
COMFY = "model.diffusion_model."
# Small Wan: head_dim 32 -> RoPE split 12/10/10 (all even).
SMALL = VideoDiTConfig(dim=64, ffn_dim=96, num_heads=2, num_layers=2, in_dim=4, out_dim=4, text_dim=24,
                       freq_dim=256)


def _tsv_rows():
    if not os.path.exists(TSV):
        pytest.skip(f"{TSV} not found")
    rows = []
    for line in open(TSV):
        wan, wshape, diff, dshape = line.rstrip("\n").split("\t")
        rows.append((wan, tuple(int(s) for s in wshape.strip("[]").split(",")), diff))
    return rows


def _wan_names(cfg: VideoDiTConfig) -> dict[str, tuple[int, ...]]:
    """Original Wan key -> torch shape for any size (written from WAN_SPEC §2.1, independently of dit.py)."""
    d, f, (pt, ph, pw) = cfg.dim, cfg.ffn_dim, cfg.patch_size
    s = {"patch_embedding.weight": (d, cfg.in_dim, pt, ph, pw), "patch_embedding.bias": (d,),
         "text_embedding.0.weight": (d, cfg.text_dim), "text_embedding.0.bias": (d,),
         "text_embedding.2.weight": (d, d), "text_embedding.2.bias": (d,),
         "time_embedding.0.weight": (d, cfg.freq_dim), "time_embedding.0.bias": (d,),
         "time_embedding.2.weight": (d, d), "time_embedding.2.bias": (d,),
         "time_projection.1.weight": (6 * d, d), "time_projection.1.bias": (6 * d,)}
    for i in range(cfg.num_layers):
        b = f"blocks.{i}."
        s[b + "modulation"] = (1, 6, d)
        for a in ("self_attn", "cross_attn"):
            for m in "qkvo":
                s[f"{b}{a}.{m}.weight"], s[f"{b}{a}.{m}.bias"] = (d, d), (d,)
            s[f"{b}{a}.norm_q.weight"] = s[f"{b}{a}.norm_k.weight"] = (d,)
        s[b + "norm3.weight"] = s[b + "norm3.bias"] = (d,)
        s[b + "ffn.0.weight"], s[b + "ffn.0.bias"] = (f, d), (f,)
        s[b + "ffn.2.weight"], s[b + "ffn.2.bias"] = (d, f), (d,)
    s["head.modulation"] = (1, 2, d)
    s["head.head.weight"], s["head.head.bias"] = (cfg.out_dim * pt * ph * pw, d), (cfg.out_dim * pt * ph * pw,)
    return s


def _random_wan(cfg, dtype=np.float32, seed=0):
    rng = np.random.default_rng(seed)
    return {k: (rng.standard_normal(s) * 0.2).astype(dtype) for k, s in _wan_names(cfg).items()}


def _leaves_equal_shapes(a, b):
    la, lb = jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves_with_path(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for (pa, xa), (_, xb) in zip(la, lb):
        assert tuple(xa.shape) == tuple(xb.shape), jax.tree_util.keystr(pa)


# ---------------------------------------------------------------------------------------------
# mapping


def test_diffusers_mapping_matches_key_table():
    rows = _tsv_rows()
    assert len(rows) == 825
    for wan, _, diff in rows:
        assert diffusers_to_wan(diff) == wan, diff
    assert detect_layout([r[2] for r in rows]) == ("diffusers", "")
    assert detect_layout([r[0] for r in rows]) == ("wan", "")
    assert detect_layout([COMFY + r[0] for r in rows]) == ("wan", COMFY)
    assert detect_layout([COMFY + r[2] for r in rows]) == ("diffusers", COMFY)


def test_wan_layout_roundtrip_values(tmp_path):
    """Every Wan tensor lands at the right place with the right transpose; dtype is kept / cast."""
    from forewam_jax.video_dit import init_video_dit

    sd = _random_wan(SMALL, ml_dtypes.bfloat16)
    p = tmp_path / "w.safetensors"
    write_safetensors(str(p), sd)
    params, info = convert_dit(str(p), SMALL)
    assert info["layout"] == "wan" and info["dtype"] == "bfloat16"
    ref = jax.eval_shape(lambda: init_video_dit(SMALL, jax.random.PRNGKey(0)))
    _leaves_equal_shapes(params, ref)
    assert all(x.dtype == ml_dtypes.bfloat16 for x in jax.tree.leaves(params))
    b = params["blocks"]
    np.testing.assert_array_equal(b["self_attn"]["q"]["kernel"][1], sd["blocks.1.self_attn.q.weight"].T)
    np.testing.assert_array_equal(b["ffn"]["0"]["kernel"][0], sd["blocks.0.ffn.0.weight"].T)
    np.testing.assert_array_equal(b["modulation"][1], sd["blocks.1.modulation"][0])
    np.testing.assert_array_equal(b["norm3"]["scale"][0], sd["blocks.0.norm3.weight"])
    np.testing.assert_array_equal(b["cross_attn"]["norm_k"]["scale"][1], sd["blocks.1.cross_attn.norm_k.weight"])
    np.testing.assert_array_equal(params["head"]["modulation"], sd["head.modulation"][0])
    np.testing.assert_array_equal(params["patch_embedding"]["kernel"],
                                  sd["patch_embedding.weight"].transpose(2, 3, 4, 1, 0))
    p32, info32 = convert_dit(str(p), SMALL, dtype=np.float32)
    assert info32["dtype"] == "float32"
    np.testing.assert_array_equal(p32["text_embedding"]["0"]["kernel"],
                                  sd["text_embedding.0.weight"].T.astype(np.float32))
    # size inference (head_dim 32 here: dim // 128 would not divide)
    from forewam_jax.weights import infer_video_config
    from forewam_jax.weights.io import open_checkpoint
    assert infer_video_config(open_checkpoint(str(p)), head_dim=32) == SMALL


# ---------------------------------------------------------------------------------------------
# errors


def _expect_error(path, cfg, *needles):
    with pytest.raises(CheckpointError) as e:
        convert_dit(str(path), cfg)
    msg = str(e.value)
    assert str(path) in msg, msg
    for n in needles:
        assert n in msg, (n, msg)
    return msg


def test_bad_inputs(tmp_path):
    sd = _random_wan(SMALL)
    good = tmp_path / "good.safetensors"
    write_safetensors(str(good), sd)

    trunc = tmp_path / "trunc.safetensors"
    trunc.write_bytes(good.read_bytes()[:-100])
    _expect_error(trunc, SMALL, "truncated", "head.head.weight")

    bad_header = tmp_path / "badheader.safetensors"
    raw = bytearray(good.read_bytes())
    raw[8:12] = b"!!!!"
    bad_header.write_bytes(bytes(raw))
    _expect_error(bad_header, SMALL, "bad safetensors header")

    renamed = dict(sd)
    renamed["blocks.1.self_attn.qq.weight"] = renamed.pop("blocks.1.self_attn.q.weight")
    p = tmp_path / "renamed.safetensors"
    write_safetensors(str(p), renamed)
    _expect_error(p, SMALL, "missing keys (1", "blocks.1.self_attn.q.weight", "unexpected keys (1",
                  "blocks.1.self_attn.qq.weight")

    wrong = dict(sd)
    wrong["blocks.0.ffn.2.weight"] = np.zeros((64, 95), np.float32)
    p = tmp_path / "wrongshape.safetensors"
    write_safetensors(str(p), wrong)
    _expect_error(p, SMALL, "shape mismatches (1", "blocks.0.ffn.2.weight", "[64, 95]")

    # a checkpoint of another size: 3 layers, wider FFN
    big = VideoDiTConfig(**{**SMALL.__dict__, "num_layers": 3, "ffn_dim": 128})
    p = tmp_path / "bigger.safetensors"
    write_safetensors(str(p), _random_wan(big))
    msg = _expect_error(p, SMALL, "layers=3", "blocks.2.ffn.0.weight", "unexpected keys")
    assert msg.count("\n") <= 4  # one message, lists truncated

    # unrecognised layout
    p = tmp_path / "notdit.safetensors"
    write_safetensors(str(p), {"foo.weight": np.zeros(3, np.float32)})
    _expect_error(p, SMALL, "unrecognised DiT checkpoint layout")


# ---------------------------------------------------------------------------------------------
# parity with diffusers WanTransformer3DModel (fp32)


@pytest.fixture(scope="module")
def diffusers_model(tmp_path_factory):
    torch = pytest.importorskip("torch")
    diffusers = pytest.importorskip("diffusers")
    from safetensors.torch import save_file

    torch.manual_seed(0)
    c = SMALL
    m = diffusers.WanTransformer3DModel(
        patch_size=c.patch_size, num_attention_heads=c.num_heads, attention_head_dim=c.head_dim,
        in_channels=c.in_dim, out_channels=c.out_dim, text_dim=c.text_dim, freq_dim=c.freq_dim,
        ffn_dim=c.ffn_dim, num_layers=c.num_layers, cross_attn_norm=True, qk_norm="rms_norm_across_heads",
        eps=c.eps).eval()
    with torch.no_grad():  # every parameter random (norm weights, tables and biases included)
        for _, p in m.named_parameters():
            p.normal_(0.0, 0.2 if p.ndim > 1 else 0.3)
    sd = {k: v.detach().contiguous() for k, v in m.state_dict().items()}
    # Diffusers -> Wan from the key table in shared/docs (independent of dit.py), blocks 0..1 only.
    table = {diff: wan for wan, _, diff in _tsv_rows()}
    wan_sd = {table[k]: v for k, v in sd.items()}
    assert len(wan_sd) == len(sd) == 15 + 27 * c.num_layers  # 825 = 15 + 27 * 30 for the 1.3B
    d = tmp_path_factory.mktemp("dit")
    files = {"diffusers": d / "diffusers.safetensors", "wan": d / "wan.safetensors",
             "comfy": d / "comfy.safetensors", "wan_pth": d / "wan.pth"}
    save_file(sd, str(files["diffusers"]))
    save_file(wan_sd, str(files["wan"]))
    save_file({COMFY + k: v for k, v in wan_sd.items()}, str(files["comfy"]))
    torch.save(wan_sd, str(files["wan_pth"]))

    rng = np.random.default_rng(1)
    x = rng.standard_normal((2, c.in_dim, 3, 4, 6)).astype(np.float32)  # [B, C, F, H, W]
    t = np.array([999.0, 37.5], np.float32)
    ctx = np.zeros((2, 512, c.text_dim), np.float32)  # Wan zero-pads the text context to 512 rows
    ctx[:, :7] = rng.standard_normal((2, 7, c.text_dim))
    with torch.no_grad():
        ref = m(torch.from_numpy(x), torch.from_numpy(t), torch.from_numpy(ctx), return_dict=False)[0].numpy()
    return files, (x, t, ctx), ref


_wan_forward_jit = None


@pytest.mark.parametrize("layout", ["diffusers", "wan", "comfy", "wan_pth"])
def test_parity_with_diffusers(diffusers_model, layout):
    global _wan_forward_jit
    from forewam_jax.video_dit import wan_forward

    files, (x, t, ctx), ref = diffusers_model
    params, info = convert_dit(str(files[layout]), SMALL)
    assert info["layout"] == {"diffusers": "diffusers"}.get(layout, "wan")
    assert info["prefix"] == (COMFY if layout == "comfy" else "")
    if _wan_forward_jit is None:
        _wan_forward_jit = jax.jit(wan_forward, static_argnums=(4,))
    y = _wan_forward_jit(jax.tree.map(jnp.asarray, params), jnp.asarray(x.transpose(0, 2, 3, 4, 1)),
                         jnp.asarray(t), jnp.asarray(ctx), SMALL)
    y = np.asarray(y).transpose(0, 4, 1, 2, 3)
    rel = np.abs(y - ref).max() / np.abs(ref).max()
    print(f"parity {layout}: max abs {np.abs(y - ref).max():.3e}, max rel {rel:.3e}, |ref| max {np.abs(ref).max():.3f}")
    assert y.shape == ref.shape
    assert rel < 1e-4


# ---------------------------------------------------------------------------------------------
# action DiT interpolation


def test_resize_linear_profiles():
    x = np.tile(np.arange(12, dtype=np.float32), (3, 1)) * 2.0 + 1.0  # linear along axis 1
    for ac in (False, True):
        y = resize_linear(x, 1, 8, align_corners=ac)
        assert y.shape == (3, 8)
        n, m = 12, 8
        pos = np.arange(m) * (n - 1) / (m - 1) if ac else (np.arange(m) + 0.5) * n / m - 0.5
        np.testing.assert_allclose(y, np.tile(pos * 2.0 + 1.0, (3, 1)), rtol=1e-6)
    c = np.full((5, 7), 3.25, np.float32)
    np.testing.assert_allclose(resize_linear(c, 0, 3), 3.25)
    np.testing.assert_allclose(resize_linear(c, 1, 4), 3.25)
    np.testing.assert_array_equal(resize_linear(c, 1, 7), c)


def test_interpolate_action_dit_shapes_and_values():
    from forewam_jax.action_dit import action_dit_spec
    from forewam_jax.layers import materialize
    from forewam_jax.video_dit import init_video_dit

    cfg = get_config("tiny")  # video d 64 / ffn 128 -> action d 48 / ffn 96, inner 64
    video = jax.tree.map(np.asarray, init_video_dit(cfg.video, jax.random.PRNGKey(0)))
    d, f, da, fa, L = cfg.video.dim, cfg.video.ffn_dim, cfg.action.dim, cfg.action.ffn_dim, cfg.video.num_layers
    # FFN up-projection linear along both resized axes, time_projection linear within each chunk.
    ii, jj = np.meshgrid(np.arange(d), np.arange(f), indexing="ij")
    video["blocks"]["ffn"]["0"]["kernel"] = np.stack([ii * 0.5 + jj * 0.25 + l for l in range(L)]).astype(np.float32)
    tp = np.tile(np.arange(d, dtype=np.float32), 6) + np.repeat(np.arange(6) * 100.0, d)
    video["time_projection"]["1"]["kernel"] = np.tile(tp, (d, 1)).astype(np.float32)
    video["blocks"]["self_attn"]["norm_q"]["scale"] = np.full((L, d), 2.5, np.float32)

    act = interpolate_action_dit(video, cfg, jax.random.PRNGKey(1))
    ref = jax.eval_shape(lambda: materialize(action_dit_spec(cfg), jax.random.PRNGKey(0)))
    _leaves_equal_shapes(act, ref)

    pd = (np.arange(da) + 0.5) * d / da - 0.5
    pf = (np.arange(fa) + 0.5) * f / fa - 0.5
    want = np.stack([pd[:, None] * 0.5 + pf[None, :] * 0.25 + l for l in range(L)])
    np.testing.assert_allclose(act["blocks"]["ffn"]["0"]["kernel"], want, rtol=1e-5, atol=1e-4)
    tpa = act["time_projection"]["1"]["kernel"]  # [da, 6 da]: chunk j = pd + 100 j, rows constant
    np.testing.assert_allclose(tpa, np.tile(np.tile(pd, 6) + np.repeat(np.arange(6) * 100.0, da), (da, 1)),
                               rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(act["blocks"]["self_attn"]["norm_q"]["scale"], 2.5)  # inner axis kept
    q = act["blocks"]["self_attn"]["q"]["kernel"]  # [L, da, inner]: input axis resized, inner kept
    np.testing.assert_allclose(q, np.stack([resize_linear(w, 0, da) for w in video["blocks"]["self_attn"]["q"]["kernel"]]),
                               rtol=1e-6)
    assert act["head"]["head"]["kernel"].shape == (da, cfg.action_dim)
    assert np.abs(act["action_in"]["kernel"]).sum() > 0  # random, not zeros


# ---------------------------------------------------------------------------------------------
# full-size 1.3B key/shape check


@pytest.mark.slow
def test_full_size_fake_checkpoint(tmp_path):
    """A fake Wan2.1-T2V-1.3B file (the 825 keys and shapes of dit_1p3b_keys.tsv, bf16, ~2.8 GB) converts
    to exactly the eval_shape tree of the `wan2.1-1.3b` preset; prints peak RAM and time."""
    from forewam_jax.video_dit import init_video_dit

    rows = _tsv_rows()
    assert {w: s for w, s, _ in rows} == _wan_names(get_config("wan2.1-1.3b").video)
    bf16 = np.dtype(ml_dtypes.bfloat16)

    def fill(k, shape):  # tensor k holds the constant k / 1024 (rounded to bf16)
        return lambda: np.full(shape, k / 1024.0, bf16)

    p = tmp_path / "diffusion_pytorch_model.safetensors"
    t0 = time.time()
    write_safetensors(str(p), [(w, s, bf16, fill(k, s)) for k, (w, s, _) in enumerate(rows)])
    t_write = time.time() - t0
    size = p.stat().st_size
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    t0 = time.time()
    try:
        params, info = convert_dit(str(p))  # size inferred
    finally:
        p.unlink()  # 2.8 GB: do not leave it in pytest's kept tmp dirs
    t_conv = time.time() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(f"\nfull-size: file {size / 1e9:.2f} GB written in {t_write:.1f} s; converted in {t_conv:.1f} s; "
          f"peak RSS {peak / 1e9:.2f} GB (before {rss0 / 1e9:.2f} GB; model {info['num_params'] * 2 / 1e9:.2f} GB)")
    cfg = get_config("wan2.1-1.3b").video
    assert info["config"] == cfg and info["dtype"] == "bfloat16" and info["num_params"] == 1_418_996_800
    ref = jax.eval_shape(lambda: init_video_dit(cfg, jax.random.PRNGKey(0)))
    _leaves_equal_shapes(params, ref)
    assert all(x.dtype == bf16 for x in jax.tree.leaves(params))
    k = {w: i for i, (w, _, _) in enumerate(rows)}
    for layer in (0, 17, 29):
        assert float(params["blocks"]["ffn"]["2"]["kernel"][layer, 5, 7]) == float(
            np.asarray(k[f"blocks.{layer}.ffn.2.weight"] / 1024.0, bf16))
    assert float(params["head"]["modulation"][1, 3]) == float(np.asarray(k["head.modulation"] / 1024.0, bf16))
    # Peak is the output tree plus one tensor (plus what the process held before), well under 2x model.
    assert peak - rss0 < 1.5 * info["num_params"] * 2 + 0.3e9


# ---------------------------------------------------------------------------------------------
# CLI


def test_convert_cli(tmp_path, monkeypatch, capsys):
    import hashlib

    from forewam_jax import convert as cv

    cfg = get_config("tiny")
    src = tmp_path / "dit.safetensors"
    sd = _random_wan(cfg.video, ml_dtypes.bfloat16)
    write_safetensors(str(src), {COMFY + k: v for k, v in sd.items()})
    out = tmp_path / "out"
    assert cv.main(["--dit", str(src), "--out", str(out), "--preset", "tiny", "--init-action-dit",
                    "--dtype", "float32"]) == 0
    params, man = cv.load_converted(str(out))
    assert sorted(params) == ["action_dit", "video_dit"]
    ref, _ = convert_dit(str(src), cfg.video, dtype=np.float32)
    for a, b in zip(jax.tree.leaves(params["video_dit"]), jax.tree.leaves(ref)):
        np.testing.assert_array_equal(np.asarray(a), b)
    vd = man["components"]["video_dit"]
    assert vd["layout"] == "wan" and vd["prefix"] == COMFY and vd["dtype"] == ["float32"]
    assert vd["files"][0]["sha256"] == hashlib.sha256(src.read_bytes()).hexdigest()
    assert man["total_params"] == vd["num_params"] + man["components"]["action_dit"]["num_params"]
    assert not [p for p in os.listdir(tmp_path) if ".tmp-" in p]  # no leftovers

    assert cv.main(["--dit", str(src), "--out", str(out)]) == 2  # exists
    assert "exists" in capsys.readouterr().err
    monkeypatch.setitem(cv.COMPONENTS, "vae", ("forewam_jax.weights._not_written_yet", "convert_vae"))
    assert cv.main(["--dit", str(src), "--vae", "x.pth", "--out", str(tmp_path / "o2")]) == 2
    assert "VAE conversion not available yet" in capsys.readouterr().err
    assert not (tmp_path / "o2").exists()
