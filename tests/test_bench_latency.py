"""bench/latency.py: the stage table on the tiny preset, a CPU run end to end, compact vs padded context."""

from __future__ import annotations

import json

import pytest

from bench import latency


def test_compact_and_padded_context_rows(tmp_path, capsys):
    out = tmp_path / "lat.json"
    latency.main(["--preset", "tiny", "--batch", "2", "--dtype", "float32", "--context", "compact", "padded",
                  "--warmup", "1", "--repeats", "1", "--out", str(out)])
    data = json.loads(out.read_text())
    assert data["device"].startswith("cpu") and data["preset"] == "tiny"
    compact, padded = data["rows"]
    # tiny: text_len 8, the bench's instruction 4 rows -> 4 + 1 padding row + proprio, or 8 + proprio
    assert (compact["context"], padded["context"]) == ("compact", "padded")
    assert (compact["context_rows"], padded["context_rows"]) == (6, 9)
    assert compact["prefill_gflop"] < padded["prefill_gflop"]
    assert compact["denoise_step_gflop"] < padded["denoise_step_gflop"]
    for row in data["rows"]:
        for k in ("vae_encode_ms", "prefill_ms", "denoise_step_ms", "policy_10step_ms", "policy_2step_ms",
                  "prefill_gflop", "denoise_step_gflop"):
            assert row[k] > 0, k
    assert padded["max_abs_diff_vs_first"] < 1e-5  # the same actions for the same weights and inputs
    assert "policy_10step_ms" in capsys.readouterr().out


def test_action_kv_layouts_rows(tmp_path):
    """--action-kv concat slots: one row each, the same actions; the slots row times the step only
    inside the policy (its buffers are carried), every row gives the step from the policy's times."""
    out = tmp_path / "lat.json"
    latency.main(["--preset", "tiny", "--batch", "1", "--dtype", "float32", "--action-kv", "concat", "slots",
                  "--warmup", "1", "--repeats", "2", "--out", str(out)])
    concat, slots = json.loads(out.read_text())["rows"]
    assert (concat["action_kv_layout"], slots["action_kv_layout"]) == ("concat", "slots")
    assert concat["denoise_step_ms"] > 0 and slots["denoise_step_ms"] is None
    for row in (concat, slots):
        assert row["denoise_step_ms_from_policy"] == pytest.approx(
            (row["policy_10step_ms"] - row["policy_2step_ms"]) / 8)
    assert slots["max_abs_diff_vs_first"] < 1e-5
    with pytest.raises(SystemExit):
        latency.main(["--action-kv", "ring"])


def test_small_instruction_is_compact():
    """The 20-token instruction of the wan2.1-1.3b and small presets: 22 context rows, or 513 padded."""
    from forewam_jax import get_config

    cfg = get_config("small")
    assert latency.make_obs(cfg, 1)["text_context"].shape[1] == 20
    assert latency.make_obs(cfg, 1, context="padded")["text_context"].shape[1] == cfg.video.text_len
    with pytest.raises(SystemExit):
        latency.main(["--context", "short"])


def test_flops_only_counts_without_weights(tmp_path):
    """--flops-only traces abstract shapes: the compact context costs fewer FLOPs and a smaller cache."""
    out = tmp_path / "flops.json"
    latency.main(["--preset", "tiny", "--batch", "1", "3", "--dtype", "bfloat16", "--context", "compact", "padded",
                  "--flops-only", "--out", str(out)])
    rows = {(r["batch"], r["context"]): r for r in json.loads(out.read_text())["rows"]}
    assert len(rows) == 4
    for b in (1, 3):
        c, p = rows[(b, "compact")], rows[(b, "padded")]
        assert c["prefill_gflop"] < p["prefill_gflop"] and c["kv_cache_gb"] < p["kv_cache_gb"]
        assert "prefill_ms" not in c
    # linear in the batch
    assert rows[(3, "padded")]["prefill_gflop"] == pytest.approx(3 * rows[(1, "padded")]["prefill_gflop"])


def test_trace_row_and_stages_written_as_they_finish(tmp_path, monkeypatch):
    """--trace N: N policy calls under the profiler, summarized in the row (on the CPU: the host's
    threads). A run stopped mid-row keeps the stages it finished, marked partial."""
    out = tmp_path / "lat.json"
    latency.main(["--preset", "tiny", "--batch", "1", "--dtype", "float32", "--warmup", "1", "--repeats", "1",
                  "--trace", "2", "--trace-dir", str(tmp_path / "tr"), "--out", str(out)])
    (row,) = json.loads(out.read_text())["rows"]
    t = row["trace_policy_10step"]
    assert t["calls"] == 2 and t["wall_ms_per_call"] > 0 and "error" not in t
    assert t["streams"] and t["ops"] and all(r["busy_ms_per_step"] <= r["span_ms_per_step"] + 1e-9
                                             for r in t["streams"])
    assert "partial" not in row

    real, calls = latency.timed, []

    def timed(fn, *args, **kw):  # VAE and prefill run; the third stage, the denoise step, is "killed"
        calls.append(fn)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(fn, *args, **kw)

    monkeypatch.setattr(latency, "timed", timed)
    with pytest.raises(KeyboardInterrupt):
        latency.main(["--preset", "tiny", "--batch", "1", "--dtype", "float32", "--warmup", "1", "--repeats", "1",
                      "--out", str(out)])
    (row,) = json.loads(out.read_text())["rows"]
    assert row["partial"] is True and row["vae_encode_ms"] > 0 and row["prefill_ms"] > 0
    assert "denoise_step_ms" not in row
