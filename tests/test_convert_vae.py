"""Wan VAE checkpoint conversion (forewam_jax/weights/vae.py): both layouts, parity of our encode /
decode with diffusers' AutoencoderKLWan on converted weights, clear errors, full-size key/shape check.

Torch and diffusers are needed only for the parity tests (skipped without them)."""

from __future__ import annotations

import os
from pathlib import Path
import re
import time

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from forewam_jax import vae
from forewam_jax.config import VAEConfig
from forewam_jax.weights.io import CheckpointError, open_checkpoint, write_safetensors
from forewam_jax.weights.vae import (convert_vae, detect_vae_layout, diffusers_to_wan_vae, expected_vae_shapes,
                                     plan_vae)

TSV = str(Path(__file__).resolve().parents[2] / "shared/docs/wan_keys/vae_keys.tsv")
# Small Wan VAE: 4 stages (spatial x8, temporal x4 as diffusers' 1+4k chunking needs), one residual
# block per stage (exercises the general up_blocks -> upsamples index b*(R+2)+p, not just j//4),
# z_dim 16 so the latent mean/std apply.
CFG = VAEConfig(dim=8, z_dim=16, dim_mult=(1, 2, 2, 2), num_res_blocks=1,
                temporal_downsample=(False, True, True))
H, W = 16, 24
TOL = 1e-4

_FAST = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
_encode = jax.jit(vae.encode, static_argnums=1, compiler_options=_FAST)
_decode = jax.jit(vae.decode, static_argnums=1, compiler_options=_FAST)


def _tsv_rows():
    if not os.path.exists(TSV):
        pytest.skip(f"{TSV} not found")
    rows = []
    for line in open(TSV):
        wan, shape, diff = line.rstrip("\n").split("\t")
        rows.append((wan, tuple(int(s) for s in shape.strip("[]").split(",")), diff))
    return rows


def _to_original(key: str, nrb: int) -> str:
    """diffusers -> original Wan key, written from the WAN_SPEC §3.7 table (independently of weights/vae.py)."""
    res = [("norm1.gamma", "residual.0.gamma"), ("conv1.", "residual.2."), ("norm2.gamma", "residual.3.gamma"),
           ("conv2.", "residual.6."), ("conv_shortcut.", "shortcut.")]

    def inner(rest):
        for a, b in res:
            if rest.startswith(a):
                return b + rest[len(a):]
        return rest

    for a, b in (("quant_conv.", "conv1."), ("post_quant_conv.", "conv2.")):
        if key.startswith(a):
            return b + key[len(a):]
    part, rest = key.split(".", 1)
    for a, b in (("conv_in.", "conv1."), ("norm_out.", "head.0."), ("conv_out.", "head.2.")):
        if rest.startswith(a):
            return f"{part}.{b}{rest[len(a):]}"
    if m := re.fullmatch(r"mid_block\.(resnets\.0|attentions\.0|resnets\.1)\.(.+)", rest):
        j = {"resnets.0": 0, "attentions.0": 1, "resnets.1": 2}[m[1]]
        return f"{part}.middle.{j}.{inner(m[2]) if j != 1 else m[2]}"
    if m := re.fullmatch(r"down_blocks\.(\d+)\.(.+)", rest):
        return f"encoder.downsamples.{m[1]}.{inner(m[2])}"
    if m := re.fullmatch(r"up_blocks\.(\d+)\.resnets\.(\d+)\.(.+)", rest):
        return f"decoder.upsamples.{int(m[1]) * (nrb + 2) + int(m[2])}.{inner(m[3])}"
    if m := re.fullmatch(r"up_blocks\.(\d+)\.upsamplers\.0\.(.+)", rest):
        return f"decoder.upsamples.{int(m[1]) * (nrb + 2) + nrb + 1}.{m[2]}"
    raise AssertionError(f"unmapped diffusers key {key}")


def _relerr(ours, ref) -> float:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    return float(np.max(np.abs(ours - ref)) / np.max(np.abs(ref)))


# ------------------------------------------------------------------------------------------------
# Key mapping and full-size config (no torch, no data)
# ------------------------------------------------------------------------------------------------

class _Shape:
    """Header-only tensor: shape and dtype, no data."""

    def __init__(self, shape, dtype=np.float32):
        self.shape, self.dtype = tuple(shape), np.dtype(dtype)

    def load(self):
        raise AssertionError("plan_vae must not read data")


def test_tsv_rename_and_shapes():
    rows = _tsv_rows()
    assert len(rows) == 194
    assert [diffusers_to_wan_vae(d, 2) for _, _, d in rows] == [w for w, _, _ in rows]
    assert expected_vae_shapes(VAEConfig()) == {w: s for w, s, _ in rows}
    assert sum(int(np.prod(s)) for _, s, _ in rows) == 126_892_531


@pytest.mark.parametrize("col", [0, 2], ids=["wan", "diffusers"])
def test_full_size_plan_infers_release_config(col):
    rows = _tsv_rows()
    for prefix in ("", "vae."):
        p = plan_vae({prefix + r[col]: _Shape(r[1]) for r in rows})
        assert p["layout"] == {0: "wan", 2: "diffusers"}[col] and p["prefix"] == prefix
        assert p["config"] == VAEConfig()
        assert len(p["plan"]) == 194


def test_detect_layout():
    assert detect_vae_layout(["encoder.conv1.weight", "decoder.conv1.weight"]) == ("wan", "")
    assert detect_vae_layout(["first_stage_model.encoder.conv_in.weight"]) == ("diffusers", "first_stage_model.")
    with pytest.raises(ValueError):
        detect_vae_layout(["blocks.0.self_attn.q.weight"])


# ------------------------------------------------------------------------------------------------
# Parity with diffusers AutoencoderKLWan
# ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def ref(tmp_path_factory):
    """A random small diffusers AutoencoderKLWan saved in both layouts."""
    torch = pytest.importorskip("torch")
    diffusers = pytest.importorskip("diffusers")
    torch.manual_seed(0)
    model = diffusers.AutoencoderKLWan(base_dim=CFG.dim, z_dim=CFG.z_dim, dim_mult=list(CFG.dim_mult),
                                       num_res_blocks=CFG.num_res_blocks, attn_scales=[],
                                       temperal_downsample=list(CFG.temporal_downsample), dropout=0.0).eval()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, prm in model.named_parameters():
            if name.endswith("gamma"):  # != 1, so a missing / misplaced gamma is detected
                prm.copy_(0.5 + torch.rand(prm.shape, generator=g))
            elif name.endswith("bias"):
                prm.copy_(0.1 * torch.randn(prm.shape, generator=g))
            else:
                fan_in = int(np.prod(prm.shape[1:]))
                prm.copy_(torch.randn(prm.shape, generator=g) / np.sqrt(fan_in))
        # keep the decoder output mostly inside the [-1, 1] clamp so decode parity is meaningful
        model.decoder.conv_out.weight.mul_(0.3)
    d = tmp_path_factory.mktemp("vae")
    model.save_pretrained(d / "diffusers", safe_serialization=True)
    st_path = str(d / "diffusers" / "diffusion_pytorch_model.safetensors")
    sd = model.state_dict()
    orig = {_to_original(k, CFG.num_res_blocks): v.clone() for k, v in sd.items()}
    assert len(orig) == len(sd)
    pth_path = str(d / "Wan2.1_VAE.pth")
    torch.save(orig, pth_path)
    return {"torch": torch, "model": model, "st": st_path, "pth": pth_path, "sd": sd, "dir": d}


@pytest.fixture(scope="module")
def converted(ref):
    out = {}
    for name in ("st", "pth"):
        t0 = time.perf_counter()
        params, info = convert_vae(ref[name], return_info=True)  # config inferred from the shapes
        out[name] = (params, info, time.perf_counter() - t0)
    return out


def test_convert_both_layouts(ref, converted):
    (p_st, i_st, _), (p_pth, i_pth, _) = converted["st"], converted["pth"]
    assert i_st["layout"] == "diffusers" and i_pth["layout"] == "wan"
    assert i_st["config"] == CFG and i_pth["config"] == CFG
    want = jax.eval_shape(lambda: vae.init_vae_params(CFG, jax.random.key(0)))
    for p in (p_st, p_pth):
        assert jax.tree.structure(p) == jax.tree.structure(want)
        assert jax.tree.map(lambda a: a.shape, p) == jax.tree.map(lambda a: a.shape, want)
        assert all(a.dtype == np.float32 for a in jax.tree.leaves(p))
    # both layouts give identical trees; flatten_vae_params inverts the conversion exactly
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(p_st), jax.tree.leaves(p_pth)))
    back = vae.flatten_vae_params(p_pth)
    for k, v in ref["sd"].items():
        np.testing.assert_array_equal(back[_to_original(k, CFG.num_res_blocks)], v.numpy())
    # explicit cfg is accepted too, and dtype casts
    p16 = convert_vae(ref["st"], cfg=CFG, dtype=jnp.bfloat16)
    assert all(a.dtype == ml_dtypes.bfloat16 for a in jax.tree.leaves(p16))


@pytest.mark.parametrize("T", [1, 9])
def test_parity_with_diffusers(ref, converted, T, capsys):
    torch, model = ref["torch"], ref["model"]
    params = jax.tree.map(jnp.asarray, converted["pth"][0])
    rng = np.random.default_rng(T)
    video = rng.uniform(-1, 1, (2, T, H, W, 3)).astype(np.float32)  # ours: channels-last
    mean = np.asarray(vae.LATENT_MEAN, np.float32)
    std = np.asarray(vae.LATENT_STD, np.float32)

    with torch.no_grad():
        mu_ref = model.encode(torch.from_numpy(video.transpose(0, 4, 1, 2, 3))).latent_dist.mean.numpy()
    mu_ref = mu_ref.transpose(0, 2, 3, 4, 1)  # [B, F, h, w, z]
    z_ref = (mu_ref - mean) / std  # diffusers returns the un-normalised posterior (§3.5)
    z = np.asarray(_encode(params, CFG, jnp.asarray(video)))
    assert z.shape == z_ref.shape == (2, 1 + (T - 1) // 4, H // 8, W // 8, 16)
    enc_err = _relerr(z, z_ref)

    zin = rng.standard_normal(z.shape).astype(np.float32)  # normalised latents
    with torch.no_grad():
        x_ref = model.decode(torch.from_numpy((zin * std + mean).transpose(0, 4, 1, 2, 3))).sample.numpy()
    x_ref = x_ref.transpose(0, 2, 3, 4, 1)
    x = np.asarray(_decode(params, CFG, jnp.asarray(zin)))
    assert x.shape == x_ref.shape == video.shape
    assert np.mean(np.abs(x_ref) < 0.999) > 0.9, "decoder output mostly clamped: parity would be vacuous"
    dec_err = _relerr(x, x_ref)
    with capsys.disabled():
        print(f"\n[vae parity T={T}] encode max rel err {enc_err:.2e}, decode max rel err {dec_err:.2e}")
    assert enc_err < TOL and dec_err < TOL

    # Negative control: one RMS gamma reset to its init value (ones) is far outside the tolerance,
    # so the comparison above does see every gamma (same shapes: no recompile).
    def reset(tree, path):
        tree = jax.tree.map(lambda a: a, tree)
        node = tree
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = jnp.ones_like(node[path[-1]])
        return tree

    bad_e = reset(params, ("encoder", "downsamples", "0", "residual", "3", "gamma"))
    bad_d = reset(params, ("decoder", "upsamples", "9", "residual", "0", "gamma"))
    assert _relerr(_encode(bad_e, CFG, jnp.asarray(video)), z_ref) > 100 * TOL
    assert _relerr(_decode(bad_d, CFG, jnp.asarray(zin)), x_ref) > 100 * TOL


def test_parity_safetensors_layout(ref, converted):
    """The diffusers-file params decode identically to the .pth ones (tree equality is checked above);
    one T=5 encode against diffusers on them as an end-to-end check of that path."""
    torch, model = ref["torch"], ref["model"]
    params = jax.tree.map(jnp.asarray, converted["st"][0])
    video = np.random.default_rng(5).uniform(-1, 1, (1, 5, H, W, 3)).astype(np.float32)
    with torch.no_grad():
        mu_ref = model.encode(torch.from_numpy(video.transpose(0, 4, 1, 2, 3))).latent_dist.mean.numpy()
    z_ref = (mu_ref.transpose(0, 2, 3, 4, 1) - np.asarray(vae.LATENT_MEAN)) / np.asarray(vae.LATENT_STD)
    err = _relerr(_encode(params, CFG, jnp.asarray(video)), z_ref)
    print(f"[vae parity T=5, diffusers-file params] encode max rel err {err:.2e}")
    assert err < TOL


# ------------------------------------------------------------------------------------------------
# Errors
# ------------------------------------------------------------------------------------------------

def _np_state(ref) -> dict[str, np.ndarray]:
    return {k: v.numpy() for k, v in ref["sd"].items()}


def test_renamed_key(ref):
    sd = _np_state(ref)
    sd["decoder.up_blocks.1.resnets.0.norm3.gamma"] = sd.pop("decoder.up_blocks.1.resnets.0.norm2.gamma")
    path = str(ref["dir"] / "renamed.safetensors")
    write_safetensors(path, sd)
    with pytest.raises(CheckpointError) as e:
        convert_vae(path)
    msg = str(e.value)
    assert msg.startswith(path) and "diffusers layout" in msg
    assert "missing keys (1" in msg and "decoder.upsamples.3.residual.3.gamma" in msg  # b*(R+2)+p = 1*3+0
    assert "unexpected keys (1" in msg and "decoder.up_blocks.1.resnets.0.norm3.gamma" in msg


def test_missing_gamma_in_pth(ref):
    torch = ref["torch"]
    orig = {_to_original(k, CFG.num_res_blocks): v for k, v in ref["sd"].items()}
    del orig["encoder.middle.1.norm.gamma"]
    path = str(ref["dir"] / "missing.pth")
    torch.save(orig, path)
    with pytest.raises(CheckpointError) as e:
        convert_vae(path, cfg=CFG)
    msg = str(e.value)
    assert msg.startswith(path) and "wan layout" in msg and "missing keys (1" in msg
    assert "encoder.middle.1.norm.gamma" in msg and "unexpected" not in msg


def test_wrong_shape(ref):
    sd = _np_state(ref)
    sd["encoder.conv_out.weight"] = sd["encoder.conv_out.weight"][:, :, :, :2]
    path = str(ref["dir"] / "shape.safetensors")
    write_safetensors(path, sd)
    with pytest.raises(CheckpointError) as e:
        convert_vae(path)
    msg = str(e.value)
    assert msg.startswith(path) and "shape mismatches (1" in msg
    assert "encoder.conv_out.weight (= encoder.head.2.weight): checkpoint [32, 16, 3, 2, 3], " \
           "expected [32, 16, 3, 3, 3]" in msg
    assert "missing" not in msg


def test_config_mismatch(ref):
    with pytest.raises(CheckpointError) as e:
        convert_vae(ref["st"], cfg=VAEConfig(dim=8, z_dim=16, dim_mult=(1, 2, 2, 2), num_res_blocks=2))
    msg = str(e.value)
    assert msg.startswith(ref["st"]) and "looks like dim=8, z_dim=16, dim_mult=(1, 2, 2, 2), num_res_blocks=1" in msg
    assert "missing keys" in msg


def test_truncated_files(ref):
    for src, name in ((ref["st"], "trunc.safetensors"), (ref["pth"], "trunc.pth")):
        data = open(src, "rb").read()
        path = str(ref["dir"] / name)
        with open(path, "wb") as f:
            f.write(data[: len(data) - 1000])
        with pytest.raises(CheckpointError) as e:
            convert_vae(path)
        msg = str(e.value)
        assert msg.startswith(path), msg
        if name.endswith(".safetensors"):  # the header survives: the error names the cut tensor
            m = re.search(r"tensor '([^']+)'", msg)
            assert "truncated" in msg and m and m[1] in open_checkpoint(src), msg
        else:  # the zip directory (at the end) is gone: only the file can be named
            assert "truncated" in msg, msg


def test_not_a_vae(tmp_path):
    path = str(tmp_path / "dit.safetensors")
    write_safetensors(path, {"blocks.0.self_attn.q.weight": np.zeros((2, 2), np.float32)})
    with pytest.raises(CheckpointError, match=re.escape(path) + ".*not a Wan2.1 VAE checkpoint"):
        convert_vae(path)


def test_in_memory_mapping_and_bf16_kept(ref):
    sd = {k: v.numpy().astype(ml_dtypes.bfloat16) for k, v in ref["sd"].items()}
    params = convert_vae(sd)
    assert all(a.dtype == ml_dtypes.bfloat16 for a in jax.tree.leaves(params))
    path = str(ref["dir"] / "bf16.safetensors")
    write_safetensors(path, sd)
    params2 = convert_vae(path)
    assert all(a.dtype == ml_dtypes.bfloat16 for a in jax.tree.leaves(params2))
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(params2)))
