"""python -m data.inspect: counts on a good set, every planted fault named, clip-length checks, JSON, exit codes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from data import inspect as data_inspect
from data.synthetic import shards as synthetic_shards
from data.collate import label_id

from tests.helpers import encoded_clip, planted_samples, write_tar

ROOT = Path(__file__).resolve().parents[1]
SMALL = dict(num_clips=8, seed=0, frames=5, height=32, width=32, image_size=32, clips_per_shard=4)




@pytest.fixture(scope="module")
def good(tmp_path_factory):
    out = tmp_path_factory.mktemp("good")
    manifest = synthetic_shards.write_dataset(out=str(out), **SMALL)
    return out, manifest


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    """One fault of each kind; returns (dir, {key: member the reason names}, too-short key, damaged shard names)."""
    root = tmp_path_factory.mktemp("planted")
    goods = [encoded_clip(i) for i in range(10)]
    faults = planted_samples()
    bad_video, missing, extra_ok = faults["bad_video"], faults["missing_member"], faults["extra_member"]
    wrong_shape, bad_npy, short = faults["wrong_shape"], faults["bad_npy"], faults["too_short"]
    empty_image = dict(encoded_clip(106), **{"embodiment.png": b""})  # an empty image is a SampleError, not a cv2.error
    not_raw = {"__key__": "precomputed/000000", "features.safetensors": b"\x00" * 16,
               "meta.json": json.dumps({"task": "lift", "embodiment": "human_hand"}).encode()}
    write_tar(root / "shard-000000.tar", goods[:3] + [bad_video, missing])
    write_tar(root / "shard-000001.tar", goods[3:6] + [extra_ok, wrong_shape, bad_npy, short, empty_image, not_raw])
    full = write_tar(root / "full.tar", goods[6:10])  # truncated: its last samples are cut off mid-member
    data = Path(full).read_bytes()
    (root / "shard-000002.tar").write_bytes(data[: len(data) * 3 // 4])
    os.remove(full)
    (root / "shard-000003.tar").write_bytes(b"this is not a tar file" * 100)  # not a tar at all
    bad = {bad_video["__key__"]: "video.mp4", missing["__key__"]: "motion.npy", wrong_shape["__key__"]: "motion.npy",
           bad_npy["__key__"]: "objects.npy", empty_image["__key__"]: "embodiment.png"}
    return (root, bad, short["__key__"], extra_ok["__key__"], not_raw["__key__"],
            ["shard-000002.tar", "shard-000003.tar"])


def _run(capsys, *argv) -> tuple[int, str, str]:
    code = data_inspect.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_good_set_counts_match_the_manifest(good, tmp_path, capsys):
    out, manifest = good
    code, text, _ = _run(capsys, out, "--json", tmp_path / "r.json")
    assert code == 0
    report = json.loads((tmp_path / "r.json").read_text())
    counts = manifest["counts"]
    assert report["ok"] is True
    assert report["num_shards"] == counts["shards"] == 2
    assert report["num_samples"] == report["num_good"] == counts["clips"] == 8
    assert report["num_bad"] == report["num_not_raw"] == report["num_damaged_shards"] == 0
    assert [Path(s["shard"]).name for s in report["per_shard"]] == manifest["shards"]
    assert [s["samples"] for s in report["per_shard"]] == [4, 4]
    for group in ("per_task", "per_embodiment", "per_pair"):
        assert report[group] == counts[group], group
    assert report["label_ids"]["task"] == {t: label_id(t) for t in counts["per_task"]}
    assert report["frames"] == {"min": 5, "median": 5, "max": 5, "histogram": [{"lo": 5, "hi": 5, "count": 8}]}
    assert report["fps"] == {"15": 8} and report["frame_sizes"] == {"32x32": 8}
    assert report["hands"] == {"1": 8} and report["objects"] == {"1": 8}
    assert report["members"] == {m: 8 for m in sorted(data_inspect.MEMBERS)}
    assert report["extra_members"] == {} and report["bad_samples"] == [] and report["damaged_shards"] == []
    assert report["clip_check"] is None and report["duplicate_keys"] == []
    assert report["embodiment_image_sources"] == {e: {"rendered": n} for e, n in counts["per_embodiment"].items()}
    # The text report says the same.
    assert "2 shards, 8 samples (8 good, 0 bad, 0 not raw clips)" in text
    for name, n in counts["per_pair"].items():
        assert any(line.split() == [name, str(n)] for line in text.splitlines()), name
    assert "min 5, median 5, max 5" in text and text.rstrip().endswith("OK")
    for name, n in counts["per_embodiment"].items():
        assert f"  {name}: rendered {n}" in text


def test_json_keys_are_stable(good, tmp_path, capsys):
    out, _ = good
    assert _run(capsys, out, "--num-frames", 3, "--json", tmp_path / "r.json")[0] == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert list(report) == [
        "version", "spec", "ok", "verdict", "num_shards", "num_samples", "num_good", "num_bad", "num_not_raw",
        "num_damaged_shards", "per_shard", "per_task", "per_embodiment", "per_pair", "per_source", "label_ids",
        "frames", "fps", "frame_sizes", "embodiment_image_sizes", "embodiment_image_sources", "hands", "objects",
        "members", "extra_members",
        "not_raw", "duplicate_keys", "bad_samples", "damaged_shards", "clip_check", "provenance",
    ]
    assert report["version"] == 4 and report["spec"] == str(out)
    assert report["verdict"] == {"max_bad_fraction": 0.05, "strict": False, "bad_fraction": 0.0, "problems": False,
                                 "why": None, "allowed_departures": []}
    assert set(report["per_shard"][0]) == {"shard", "samples", "good", "bad", "not_raw", "error"}
    assert set(report["not_raw"]) == {"count", "members", "per_task", "per_embodiment", "samples"}
    assert report["clip_check"] == {"num_frames": 3, "fps": None, "too_short": [], "unusable_fps": []}
    provenance = report["provenance"]
    assert provenance["departures"] == {} and provenance["clips"] == report["num_good"]
    for e in provenance["per_embodiment"].values():  # synthetic clips: rendered masks, objects and images
        assert e["stages"] == {"data.synthetic": e["clips"]} and e["mask_sources"] == {"synthetic": e["clips"]}
        assert e["objects"] == {"synthetic": e["clips"]} and e["images"] == e["clips"]
        assert 0 < e["mask_coverage"]["min"] <= e["mask_coverage"]["max"] < 1 and e["empty_masks"] == 0


def test_json_is_written_atomically_and_through_a_symlink(good, tmp_path, capsys):
    out, _ = good
    assert _run(capsys, out, "--json", tmp_path / "r.json")[0] == 0
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]  # no temporary file left
    target, link = tmp_path / "target.json", tmp_path / "link.json"
    target.write_text("old")
    link.symlink_to(target)  # like /dev/stdout: replacing the link would replace the link itself
    assert _run(capsys, out, "--json", link)[0] == 0
    assert link.is_symlink() and json.loads(target.read_text())["ok"] is True


def test_every_planted_fault_is_named_with_its_reason(planted, tmp_path, capsys):
    root, bad, short_key, extra_key, not_raw_key, damaged = planted
    code, text, _ = _run(capsys, root, "--json", tmp_path / "r.json")
    assert code == 2  # bad input (core/cli.py)
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["ok"] is False
    by_key = {b["key"]: b for b in report["bad_samples"]}
    assert sorted(by_key) == sorted(bad) and report["num_bad"] == len(bad)
    for key, member in bad.items():
        entry = by_key[key]
        assert entry["member"] == member
        assert entry["shard"].endswith(("shard-000000.tar", "shard-000001.tar"))
        assert key in entry["reason"] and entry["shard"] in entry["reason"]
        assert entry["reason"] in text  # the SampleError text, with shard and key
    assert "undecodable video" in by_key[next(k for k, m in bad.items() if m == "video.mp4")]["problem"]
    assert "missing member" in text and "unreadable .npy" in text and "3 frames, video has 5" in text
    # Damaged shards: named with the index error; the truncated one keeps its complete samples.
    shards = {Path(d["shard"]).name: d for d in report["damaged_shards"]}
    assert sorted(shards) == damaged and report["num_damaged_shards"] == 2
    assert 0 < shards["shard-000002.tar"]["samples"] < 4 and shards["shard-000003.tar"]["samples"] == 0
    for d in shards.values():
        assert d["error"] and f"{d['shard']}: {d['error']}" in text
    # Not errors: the extra member, the too-short clip (no clip check asked), the precomputed sample.
    assert report["extra_members"] == {"extra.txt": 1}
    assert report["not_raw"]["count"] == 1 and report["not_raw"]["samples"][0]["key"] == not_raw_key
    assert report["not_raw"]["members"] == {"features.safetensors": 1, "meta.json": 1}
    assert report["not_raw"]["per_task"] == {"lift": 1}
    assert "not raw clips (no video.mp4" in text
    per_shard = {Path(s["shard"]).name: s for s in report["per_shard"]}
    assert (per_shard["shard-000001.tar"]["good"], per_shard["shard-000001.tar"]["bad"],
            per_shard["shard-000001.tar"]["not_raw"]) == (5, 3, 1)
    assert report["frames"]["min"] == 3 and report["frames"]["max"] == 5
    assert {b["lo"]: b["count"] for b in report["frames"]["histogram"]}[3] == 1
    assert report["num_good"] == report["num_samples"] - len(bad) - 1
    assert extra_key not in by_key and short_key not in by_key


def test_too_short_clips_are_counted_when_asked(planted, good, tmp_path, capsys):
    root, _, short_key, *_ = planted
    code, text, _ = _run(capsys, root, "--num-frames", 5, "--json", tmp_path / "r.json")
    check = json.loads((tmp_path / "r.json").read_text())["clip_check"]
    assert code == 2
    assert [(t["key"], t["frames"], t["needed"]) for t in check["too_short"]] == [(short_key, 3, 5)]
    assert f"key {short_key!r}: 3 frames at 15 fps, needs 5" in text

    out, _ = good
    # At 7.5 fps from a 15 fps source the step is 2: 3 frames need 5 (all fit), 4 frames need 7 (none do).
    assert _run(capsys, out, "--num-frames", 3, "--fps", 7.5)[0] == 0
    code, text, _ = _run(capsys, out, "--num-frames", 4, "--fps", 7.5, "--json", tmp_path / "r.json")
    check = json.loads((tmp_path / "r.json").read_text())["clip_check"]
    assert code == 2 and len(check["too_short"]) == 8
    assert {(t["step"], t["needed"]) for t in check["too_short"]} == {(2, 7)}
    assert "8 samples too short" in text
    # 10 fps cannot be sampled from 15 fps (step 1.5): every sample is listed as unusable.
    code, text, _ = _run(capsys, out, "--num-frames", 2, "--fps", 10, "--json", tmp_path / "r.json")
    check = json.loads((tmp_path / "r.json").read_text())["clip_check"]
    assert code == 2 and len(check["unusable_fps"]) == 8 and check["too_short"] == []
    assert "cannot sample 10 fps from a 15 fps source" in text


def test_patterns_select_shards(good, capsys):
    out, _ = good
    code, text, _ = _run(capsys, f"{out}/shard-00000[1].tar")
    assert code == 0 and "1 shards, 4 samples" in text
    code, text, _ = _run(capsys, f"{out}/shard-00000{{0,1}}.tar")
    assert code == 0 and "2 shards, 8 samples" in text


def test_workers_give_the_same_report(planted):
    root = planted[0]
    from data.shards import list_shards

    shards = list_shards(str(root))
    one = data_inspect.build_report(str(root), data_inspect.inspect_shards(shards, workers=1))
    two = data_inspect.build_report(str(root), data_inspect.inspect_shards(shards, workers=2))
    assert one == two


def test_usage_errors_exit_2_with_one_line(tmp_path, good, capsys):
    out, _ = good
    for argv in ([tmp_path / "missing"], [tmp_path / "*.tar"], [out, "--fps", 15],
                 [out, "--num-frames", 0], [out, "--json", tmp_path / "no" / "r.json"]):
        code, text, err = _run(capsys, *argv)
        assert code == 2, argv
        assert text == "" and err.startswith("error: ") and err.count("\n") == 1, (argv, err)


def test_histogram_bins_many_lengths():
    bins = data_inspect._histogram(list(range(10, 110)))  # 100 distinct lengths -> 10 ranges of 10
    assert len(bins) == 10 and bins[0] == {"lo": 10, "hi": 19, "count": 10} and bins[-1]["hi"] == 109
    assert sum(b["count"] for b in bins) == 100
    assert data_inspect._histogram([5, 5, 7]) == [{"lo": 5, "hi": 5, "count": 2}, {"lo": 7, "hi": 7, "count": 1}]


def test_cli_exit_codes_through_a_subprocess(good, planted, tmp_path):
    def cli(*argv):
        return subprocess.run([sys.executable, "-m", "data.inspect", *map(str, argv)], cwd=ROOT, capture_output=True,
                              text=True, timeout=120,
                              env=dict(os.environ, PYTHONPATH=os.pathsep.join(
                                  filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))))

    ok = cli(good[0], "--json", tmp_path / "r.json")
    assert ok.returncode == 0, ok.stderr
    assert "8 samples (8 good" in ok.stdout and json.loads((tmp_path / "r.json").read_text())["ok"] is True
    bad = cli(planted[0])
    assert bad.returncode == 2 and "BAD SAMPLES: 5" in bad.stdout and "DAMAGED SHARDS: 2" in bad.stdout
    missing = cli(tmp_path / "missing")
    assert missing.returncode == 2 and missing.stdout == ""
    assert missing.stderr.startswith("error: no shards match") and missing.stderr.count("\n") == 1
    assert "Traceback" not in missing.stderr


def test_pipe_shards_are_read_sequentially(good, capsys, tmp_path):
    out, _ = good
    code, text, _ = _run(capsys, f"pipe:cat {out}/shard-00000{{0,1}}.tar", "--json", tmp_path / "r.json")
    report = json.loads((tmp_path / "r.json").read_text())
    assert code == 0 and report["num_good"] == 8 and report["per_pair"] == good[1]["counts"]["per_pair"]
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _run(capsys, empty)[0] == 2


def test_a_set_training_refuses_is_not_ok(tmp_path, capsys):
    """An empty shard set (tars without samples) and one whose only shard is a text file named .tar are not "OK"
    (exit 2, not 0): training refuses them."""
    import tarfile

    empty, damaged = tmp_path / "empty", tmp_path / "damaged"
    empty.mkdir()
    damaged.mkdir()
    tarfile.open(empty / "shard-000000.tar", "w").close()
    (damaged / "shard-000000.tar").write_text("a text file, renamed")
    for folder in (empty, damaged):
        code, text, _ = _run(capsys, folder, "--json", tmp_path / "r.json")
        assert code == 2 and text.strip().splitlines()[-1] == "NOT OK: no sample to train on (training refuses " \
            "the set)", text
        assert "NO SAMPLES: the 1 shards hold no sample to train on (training refuses the set)" in text
        assert json.loads((tmp_path / "r.json").read_text())["ok"] is False


def test_the_verdict_is_trainings(tmp_path, capsys):
    """The verdict equals what training accepts. Training skips a bad sample and a damaged shard's unread
    rest and stops only past data.max_bad_fraction; so does the verdict, listing every problem either way."""
    faults = planted_samples()
    root = tmp_path / "set"
    root.mkdir()
    write_tar(root / "shard-000000.tar", [encoded_clip(i) for i in range(20)])
    write_tar(root / "shard-000001.tar", [encoded_clip(i) for i in range(20, 39)] + [faults["bad_video"]])
    (root / "shard-000002.tar").write_bytes(b"this is not a tar file" * 100)
    code, text, _ = _run(capsys, root, "--json", tmp_path / "r.json")
    report = json.loads((tmp_path / "r.json").read_text())
    assert code == 0 and report["ok"] is True, text
    assert "BAD SAMPLES: 1" in text and "DAMAGED SHARDS: 1" in text
    assert text.strip().splitlines()[-1].startswith("OK for training, with the problems above: it skips them (2.5% ")
    assert report["verdict"]["bad_fraction"] == pytest.approx(1 / 40) and report["verdict"]["problems"] is True
    code, text, _ = _run(capsys, root, "--strict")
    assert code == 2 and text.strip().splitlines()[-1] == "NOT OK: problems found (--strict)"
    code, text, _ = _run(capsys, root, "--max-bad-fraction", 0.02)
    assert code == 2 and text.strip().splitlines()[-1] == (
        "NOT OK: 1 of 40 samples cannot be trained on (2.5% > max_bad_fraction 2.0%): training would stop")
    # Clips too short for the asked clip length count as unusable too, as training skips them.
    code, text, _ = _run(capsys, root, "--num-frames", 9)
    assert code == 2 and "40 of 40 samples cannot be trained on (100.0%" in text.strip().splitlines()[-1]
    assert _run(capsys, root, "--max-bad-fraction", 1.5)[0] == 2
