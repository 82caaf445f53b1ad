"""Torch-free checkpoint readers (forewam_jax/weights/io.py): safetensors, sharded index, .pth zip.
torch (optional) is used only to write reference files and to cross-check with torch.load."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile

import ml_dtypes
import numpy as np
import pytest

from forewam_jax.weights.io import CheckpointError, open_checkpoint, write_safetensors


def _arrays():
    rng = np.random.default_rng(0)
    return {"a.weight": rng.standard_normal((5, 7)).astype(np.float32),
            "b": rng.standard_normal((3,)).astype(ml_dtypes.bfloat16),
            "c.int": np.arange(6, dtype=np.int64).reshape(2, 3),
            "d.half": rng.standard_normal((2, 2, 2)).astype(np.float16),
            "scalar": np.array(2.5, np.float32)}


def test_safetensors_roundtrip_and_package_crosscheck(tmp_path):
    from safetensors.numpy import load_file

    arrs = _arrays()
    p = tmp_path / "x.safetensors"
    write_safetensors(str(p), arrs, metadata={"format": "pt"})
    ck = open_checkpoint(str(p))
    assert set(ck) == set(arrs) and ck.metadata == {"format": "pt"}
    for k, a in arrs.items():
        assert ck[k].shape == a.shape and ck[k].dtype == a.dtype
        np.testing.assert_array_equal(ck[k].load(), a)
    ref = load_file(str(p))  # the safetensors package (numpy API has no bf16: compare the rest)
    for k in ("a.weight", "c.int", "d.half", "scalar"):
        np.testing.assert_array_equal(ck[k].load(), ref[k])


def test_safetensors_bf16_matches_torch(tmp_path):
    torch = pytest.importorskip("torch")
    from safetensors.torch import save_file

    t = {"w": torch.randn(4, 6, dtype=torch.bfloat16), "f": torch.randn(3)}
    p = tmp_path / "t.safetensors"
    save_file(t, str(p))
    ck = open_checkpoint(str(p))
    assert ck["w"].dtype == ml_dtypes.bfloat16
    np.testing.assert_array_equal(ck["w"].load().astype(np.float32), t["w"].float().numpy())
    np.testing.assert_array_equal(ck["f"].load(), t["f"].numpy())


def test_sharded_index(tmp_path):
    arrs = _arrays()
    names = list(arrs)
    shards = {"m-00001-of-00002.safetensors": names[:2], "m-00002-of-00002.safetensors": names[2:]}
    for s, ks in shards.items():
        write_safetensors(str(tmp_path / s), {k: arrs[k] for k in ks})
    idx = tmp_path / "m.safetensors.index.json"
    idx.write_text(json.dumps({"metadata": {"total_size": 1}, "weight_map": {k: s for s, ks in shards.items() for k in ks}}))
    for ck in (open_checkpoint(str(idx)), open_checkpoint(str(tmp_path))):  # index file, or the directory
        assert ck.format == "safetensors-sharded" and set(ck) == set(arrs)
        np.testing.assert_array_equal(ck["c.int"].load(), arrs["c.int"])
    os.remove(tmp_path / "m-00002-of-00002.safetensors")
    with pytest.raises(CheckpointError, match=r"m\.safetensors\.index\.json: missing shard.*m-00002-of-00002"):
        open_checkpoint(str(idx))


def test_safetensors_errors(tmp_path):
    p = tmp_path / "x.safetensors"
    write_safetensors(str(p), _arrays())
    raw = p.read_bytes()
    for name, data, pat in [("short.safetensors", raw[:5], "truncated"),
                            ("cut.safetensors", raw[:-3], "truncated file: tensor 'scalar'"),
                            ("len.safetensors", (10 ** 9).to_bytes(8, "little") + raw[8:], "bad safetensors header length"),
                            ("json.safetensors", raw[:8] + b"x" + raw[9:], "bad safetensors header")]:
        q = tmp_path / name
        q.write_bytes(data)
        with pytest.raises(CheckpointError, match=pat) as e:
            open_checkpoint(str(q))
        assert str(q) in str(e.value)
    with pytest.raises(CheckpointError, match="no such file"):
        open_checkpoint(str(tmp_path / "nope.safetensors"))


# ---------------------------------------------------------------------------------------------
# .pth


def _torch_state(torch):
    g = torch.Generator().manual_seed(0)
    base = torch.randn(6, 8, generator=g)
    big = torch.randn(40, generator=g)
    bf = torch.randn(5, 4, generator=g).to(torch.bfloat16)
    sd = {
        "w.weight": torch.randn(3, 4, generator=g),
        "w.bias": torch.randn(3, generator=g),
        "t.transposed": base.t(),                       # non-contiguous, shares storage with ...
        "t.base": base,                                 # ... this one
        "t.offset": big[10:22].view(3, 4),              # storage offset 10
        "t.strided": big[1::3],                         # stride 3, offset 1
        "bf.weight": bf,
        "bf.col": bf[:, 1],                             # bf16 view, offset 1 stride 4
        "i.long": torch.arange(7),
        "b.bool": torch.tensor([True, False, True]),
        "h.half": torch.randn(2, 3, generator=g).half(),
        "s.scalar": torch.tensor(3.5),
    }
    return sd


@pytest.mark.parametrize("nested", [False, True])
def test_pth_reader_matches_torch_load(tmp_path, nested):
    torch = pytest.importorskip("torch")
    sd = _torch_state(torch)
    obj = {"state_dict": sd, "epoch": 3, "param": torch.nn.Parameter(torch.ones(2))} if nested else \
        __import__("collections").OrderedDict(sd)
    p = tmp_path / "m.pth"
    torch.save(obj, str(p))
    ref = torch.load(str(p), weights_only=True)
    ck = open_checkpoint(str(p))
    flat_ref = ({f"state_dict.{k}": v for k, v in ref["state_dict"].items()} | {"param": ref["param"].data}) \
        if nested else dict(ref)
    assert list(ck) == list(flat_ref)
    for k, v in flat_ref.items():
        got = ck[k].load()
        assert got.shape == tuple(v.shape), k
        want = v.float().numpy() if v.dtype == torch.bfloat16 else v.numpy()
        if v.dtype == torch.bfloat16:
            assert got.dtype == ml_dtypes.bfloat16
            got = got.astype(np.float32)
        np.testing.assert_array_equal(got, want, err_msg=k)
        assert got.flags.c_contiguous


def test_pth_reader_without_torch(tmp_path):
    """The reader never imports torch (run in a fresh interpreter); the refusal of foreign globals."""
    torch = pytest.importorskip("torch")
    p = tmp_path / "m.pth"
    torch.save({"x": torch.arange(12, dtype=torch.float32).view(3, 4).t()}, str(p))
    code = ("import sys; from forewam_jax.weights.io import open_checkpoint; c = open_checkpoint(sys.argv[1]); "
            "a = c['x'].load(); assert a.shape == (4, 3) and a[1, 2] == 9.0, a; "
            "assert 'torch' not in sys.modules; print('ok')")
    r = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr


def test_pth_rejects_foreign_globals_and_truncation(tmp_path):
    import pickle

    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    p = tmp_path / "evil.pth"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("evil/data.pkl", pickle.dumps({"x": Evil()}, protocol=2))
    with pytest.raises(CheckpointError, match="refusing to unpickle") as e:
        open_checkpoint(str(p))
    assert str(p) in str(e.value)

    torch = pytest.importorskip("torch")
    good = tmp_path / "good.pth"
    torch.save({"x": torch.randn(100)}, str(good))
    cut = tmp_path / "cut.pth"
    cut.write_bytes(good.read_bytes()[:-200])
    with pytest.raises(CheckpointError) as e:
        ck = open_checkpoint(str(cut))
        ck["x"].load()
    assert str(cut) in str(e.value)
