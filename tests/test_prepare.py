"""From raw episodes to shards the trainer accepts: data.prepare on the published PH2D and EgoDex layouts with the
tiny trajectory models, the provenance the shards carry, and the trainer's refusal of data it cannot learn from."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from data.catalogue import main as catalogue_main
from data.embodiment_image import CatalogueError, load_catalogue
from data.ingest.run import main as ingest_main
from data.prepare import REPORT, main as prepare_main
from data import fitness
from data.provenance import Survey, facts_of, stamp, survey
from data.schema import decode_sample
from data.shards import list_shards
from data.tarindex import index_shard, read_sample
from data.trajectory.run import CLIPS, load_arrays
from data.trajectory.tiny import save_tiny_models
from tests import test_ingest as layouts
from tests.test_launch import slurm  # noqa: F401 - the one-node SLURM cluster fixture
from train.main import main as train_main

ROOT = Path(__file__).resolve().parents[1]
FRAMES = 5
K_PH2D = "camera.intrinsics=[[40,0,32],[0,40,24],[0,0,1]]"
# Random weights on textured frames: every box passes a zero threshold, the masks cover part of each frame, the
# fits pass any quality bar (fit_shift off: a random disparity fits no shift).
PERMISSIVE = ["detection.box_threshold=0", "detection.text_threshold=0", "tracking.mask_threshold=0",
              "quality.max_rms_m=1e9", "quality.min_inlier_fraction=0", "quality.min_good_fraction=0",
              "camera.min_anchors=1", "camera.fit_shift=false"]
TRAIN = ["--config", str(ROOT / "configs" / "demo.yaml"), "data.num_frames=5", "data.height=32", "data.width=32",
         "data.batch_size=4", "train.max_steps=1", "train.device=cpu", "eval.every_steps=0"]
EPISODES = [("human_zed", "pick up the cup"), ("human_zed", "pick up the cup"), ("h1_inspire", "stack the blocks"),
            ("h1_inspire", "stack the blocks")]


def textured(i):
    """A frame with structure for the tiny tracker (constant frames give all-or-nothing masks)."""
    y, x = np.mgrid[0:layouts.H, 0:layouts.W]
    image = np.stack([(x * 4) % 256, (y * 5 + 10 * i) % 256, ((x + y) * 3) % 256], -1).astype(np.uint8)
    image[10:30, 10 + i:30 + i] = 250
    return image


def wrists_in_view(n, seed):
    """PH2D poses with the wrists in front of the camera (the trajectories' metric scale needs them in view)."""
    _, rot, dist = layouts.ph2d_poses(n, seed)
    rng = np.random.default_rng(seed)
    pos = np.stack([rng.uniform(-0.1, 0.1, (n, 2)), rng.uniform(-0.08, 0.08, (n, 2)), rng.uniform(0.3, 0.7, (n, 2))],
                   -1)
    return pos, rot, dist


def photos(root: Path, names, count: int = 3) -> Path:
    for name in names:
        (root / name).mkdir(parents=True, exist_ok=True)
        for i in range(count):
            image = np.random.default_rng([i, len(name)]).integers(0, 255, (40, 30 + 10 * i, 3), np.uint8)
            cv2.imwrite(str(root / name / f"{i}.png"), image)
    return root


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Raw PH2D episodes, the tiny trajectory models and a catalogue of three photos per embodiment."""
    root = tmp_path_factory.mktemp("prepare")
    for i, (embodiment, task) in enumerate(EPISODES):
        layouts.write_ph2d(root / "raw" / task.split()[-1] / f"processed_episode_{i}.hdf5", n=23, seed=i,
                           embodiment=embodiment, description=task, poses=wrists_in_view, frame=textured)
    models = [f"{section}.model={path}" for section, path in save_tiny_models(root / "models").items()]
    assert catalogue_main(["--photos", str(photos(root / "photos", ("human_zed", "h1_inspire"))),
                           "--out", str(root / "catalogue.yaml")]) == 0
    return root, models


def ph2d_args(world, out, *extra):
    root, models = world
    return ["ph2d", "--raw", str(root / "raw"), "--out", str(out), "--catalogue", str(root / "catalogue.yaml"),
            "--frames", str(FRAMES), "--image-size", "32", *models, *PERMISSIVE, K_PH2D, *extra]


def tars(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.tar"))}


def samples(folder: Path) -> list[dict]:
    out = []
    for url in list_shards(str(folder)):
        index = index_shard(url)
        out += [decode_sample(read_sample(index, i)) for i in range(len(index))]
    return out


@pytest.fixture(scope="module")
def prepared(world):
    """One uninterrupted prepare, precompute included."""
    out = world[0] / "prepared"
    precompute = ["--precompute", str(ROOT / "configs" / "demo.yaml")] + [
        f"--precompute-set={kv}" for kv in ("data.num_frames=5", "data.height=32", "data.width=32", "train.device=cpu")]
    assert prepare_main(ph2d_args(world, out, *precompute)) == 0
    return out


@pytest.mark.slow
def test_prepare_gives_tracked_masks_objects_catalogue_images_and_a_report(prepared):
    kept = samples(prepared / "trajectories")
    assert len(kept) == 8
    for sample in kept:
        objects, mask = load_arrays(prepared / "trajectories", sample["key"])
        assert np.array_equal(sample["mask"], mask) and 0 < mask.mean() < 1  # the tracked mask, not all ones
        assert sample["objects"].shape == (FRAMES, 1, 9) and np.allclose(sample["objects"], objects)
        meta = sample["meta"]
        assert [s["stage"] for s in meta["provenance"]] == ["data.ingest", "data.trajectories"]
        assert meta["mask_source"] == "tracked" and meta["objects_source"] == "tracked"
        assert meta["embodiment_image_source"] == "catalogue"
    report = json.loads((prepared / REPORT).read_text())
    assert report["stages"]["ingest"]["clips_out"] == 8 and report["stages"]["trajectories"]["clips_out"] == 8
    assert report["stages"]["precomputed"]["clips_out"] == 8
    per = report["provenance"]["per_embodiment"]
    assert set(per) == {"human_zed", "h1_inspire"} and all(e["images"] >= 2 for e in per.values())
    assert report["provenance"]["departures"] == {}
    stages = survey(list_shards(str(prepared / "precomputed"))).to_dict()["per_embodiment"]["human_zed"]["stages"]
    assert stages == {"data.ingest -> data.trajectories -> data.precompute": 4}


@pytest.mark.slow
def test_inspect_shows_the_provenance_of_each_kind_of_shard_set(prepared, tmp_path, capsys):
    from data.inspect import main as inspect_main

    expect = {"ingest": ("data.ingest", {"all_ones": 4}, {"none": 4}),
              "trajectories": ("data.ingest -> data.trajectories", {"tracked": 4}, {"tracked": 4}),
              "precomputed": ("data.ingest -> data.trajectories -> data.precompute", {"tracked": 4}, {"tracked": 4})}
    for kind, (stages, masks, objects) in expect.items():
        inspect_main([str(prepared / kind), "--json", str(tmp_path / f"{kind}.json")])
        text = capsys.readouterr().out
        human = json.loads((tmp_path / f"{kind}.json").read_text())["provenance"]["per_embodiment"]["human_zed"]
        assert human["stages"] == {stages: 4} and human["mask_sources"] == masks and human["objects"] == objects
        assert human["images"] >= 2 and f"stages          {stages} (4)" in text
        if kind != "precomputed":  # decoded: the mask as stored
            assert 0 < human["mask_coverage"]["mean"] <= 1
    assert set(json.loads((tmp_path / "ingest.json").read_text())["provenance"]["departures"]) == {"all_ones_mask",
                                                                                                  "no_objects"}


@pytest.mark.slow
def test_prepared_shards_train_raw_and_precomputed(prepared, tmp_path):
    for kind in ("trajectories", "precomputed"):
        train_main([*TRAIN, f"data.shards={prepared / kind}", f"train.output_dir={tmp_path / kind}"])
        assert (tmp_path / kind / "export").is_dir()


@pytest.mark.slow
def test_a_killed_prepare_rerun_ends_with_the_same_shards(world, prepared, tmp_path):
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "data.prepare", *ph2d_args(world, out)], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        done = [p for p in (out / "trajectories" / CLIPS).glob("*.json") if not p.name.startswith("rank-")]
        if len(done) >= 2:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.02)
    assert proc.wait(timeout=60) == -signal.SIGKILL, "prepare finished before it could be killed midway"
    assert prepare_main(ph2d_args(world, out)) == 0
    assert tars(out / "ingest") == tars(prepared / "ingest")
    assert tars(out / "trajectories") == tars(prepared / "trajectories")
    # A third call finds every stage finished and rewrites nothing.
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*.tar")}
    assert prepare_main(ph2d_args(world, out)) == 0
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps


@pytest.mark.multiprocess
@pytest.mark.slow
def test_two_processes_give_the_shards_of_one(world, prepared, tmp_path):
    out = tmp_path / "out"
    torchrun = str(Path(sys.executable).with_name("torchrun"))
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    result = subprocess.run([torchrun, "--standalone", "--nproc_per_node", "2", "-m", "data.prepare",
                             *ph2d_args(world, out)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert {json.loads(p.read_text())["done"] for p in (out / "trajectories" / CLIPS).glob("rank-*.json")} == {4}
    assert tars(out / "trajectories") == tars(prepared / "trajectories")


@pytest.mark.slow
def test_egodex_prepares_with_crops_of_the_tracked_agent(world, tmp_path):
    root, models = world
    raw = tmp_path / "egodex"
    for i in range(2):
        layouts.write_egodex(raw / "part1" / "fold_towel" / f"{i}.hdf5", n=23, seed=i, frame=textured,
                             attrs={"description": "fold the towel in half"})
    out = tmp_path / "out"
    assert prepare_main(["egodex", "--raw", str(raw), "--out", str(out), "--frames", str(FRAMES), "--image-size", "32",
                         *models, *PERMISSIVE]) == 0
    kept = samples(out / "trajectories")
    assert kept and all(s["meta"]["mask_source"] == "tracked" and s["objects"].shape[1] == 1 for s in kept)
    assert {s["meta"]["embodiment_image_source"] for s in kept} == {"agent_crop"}
    report = json.loads((out / REPORT).read_text())
    assert report["provenance"]["per_embodiment"]["human"]["images"] >= 2  # crops of different frames


@pytest.mark.slow
def test_ingest_output_is_refused_in_one_line_and_trains_when_the_departures_are_named(world, tmp_path, capsys):
    root, _ = world
    shards = tmp_path / "ingest"
    assert ingest_main(["ph2d", "--input", str(root / "raw"), "--out", str(shards), "--frames", str(FRAMES),
                        "--image-size", "32"]) == 0  # all-ones masks, no objects, first frames
    run = [*TRAIN, f"data.shards={shards}", f"train.output_dir={tmp_path / 'run'}"]
    for extra in ([], ["--dry-run"]):
        capsys.readouterr()
        with pytest.raises(SystemExit) as exc:
            train_main([*run, *extra])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "8 of 8 clips surveyed have an all-ones agent mask" in err[0]
        assert "also no_objects: 8 of 8 clips surveyed have no object trajectory" in err[0]
        assert "python -m data.prepare" in err[0] and "data.allow_departures=[all_ones_mask,no_objects]" in err[0]
    assert not (tmp_path / "run").exists()  # nothing written, no weight read
    with pytest.raises(SystemExit) as exc:
        train_main([*run, "data.allow_departures=[all_ones_mask]"])
    assert exc.value.code == 2 and "no object trajectory" in capsys.readouterr().err
    # Named, it trains: the task encoder reads an empty object set as its [CLS] alone.
    train_main([*run, "data.allow_departures=[all_ones_mask,no_objects]"])
    assert (tmp_path / "run" / "export").is_dir()
    # One catalogue image per embodiment: refused, naming the embodiments.
    (root / "one").mkdir(exist_ok=True)
    assert catalogue_main(["--photos", str(photos(root / "one-photos", ("human_zed", "h1_inspire"), 1)),
                           "--out", str(root / "one" / "catalogue.yaml"), "--min-images", "1"]) == 0
    single = tmp_path / "single"
    assert ingest_main(["ph2d", "--input", str(root / "raw"), "--out", str(single), "--frames", str(FRAMES),
                        "--image-size", "32", "--catalogue", str(root / "one" / "catalogue.yaml")]) == 0
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        train_main([*TRAIN, f"data.shards={single}", f"train.output_dir={tmp_path / 'run2'}", "--dry-run",
                    "data.allow_departures=[all_ones_mask,no_objects]"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "h1_inspire, human_zed: one embodiment image for all 4, 4 clips" in err


def test_the_survey_reads_old_shards_and_names_each_departure():
    old = {"embodiment": "h1", "missing": ["intrinsics", "mask", "objects"]}
    facts = facts_of(old)
    assert (facts.mask_source, facts.objects_source, facts.image) == ("all_ones", "none", None)
    assert facts_of({"embodiment": "h1"}).mask_source == "unknown"
    new = stamp({"embodiment": "h1"}, "data.trajectories", mask_source="tracked", mask=np.ones((2, 4, 4), bool),
                objects_source="tracked", image_png=b"png")
    assert facts_of(new).mask_source == "all_ones"  # a tracked mask over every pixel keeps no scene either
    found = Survey(of=3)
    for image in (b"a", b"a", b"b"):
        found.add(facts_of(stamp({"embodiment": "h1"}, "x", mask_source="tracked", mask=np.eye(4, dtype=bool)[None],
                                 objects_source="tracked", image_png=image)))
    assert fitness.found(found) == {}
    found.add(facts_of(stamp({"embodiment": "g"}, "x", image_png=b"c")))
    found.add(facts_of(stamp({"embodiment": "g"}, "x", image_png=b"c")))
    assert set(fitness.found(found)) == {"one_embodiment_image"}
    assert "departure one_embodiment_image" in "\n".join(fitness.report_lines(fitness.report(found)))
    with pytest.raises(ValueError, match="mask_source"):
        stamp({}, "x", mask_source="ones")


def test_the_departure_names_are_the_configs():
    import typing

    from core.config import DataConfig

    (names,) = typing.get_args(typing.get_type_hints(DataConfig)["allow_departures"])  # list[Literal[...]]
    assert list(typing.get_args(names)) == fitness.names_for("train")


def test_the_catalogue_command_checks_each_photo_and_the_count(tmp_path, capsys):
    folder = photos(tmp_path / "p", ("a", "b"), 2)
    assert catalogue_main(["--photos", str(folder), "--out", str(tmp_path / "c.yaml"), "--min-images", "3"]) == 2
    assert "embodiment 'a' has 2 photos" in capsys.readouterr().err
    assert catalogue_main(["--photos", str(folder), "--out", str(tmp_path / "c.yaml"), "--min-images", "2"]) == 0
    catalogue = load_catalogue(str(tmp_path / "c.yaml"))
    assert {k: len(v) for k, v in catalogue.images.items()} == {"a": 2, "b": 2}
    assert catalogue.choose("a", "ep/000000") == catalogue.choose("a", "ep/000000")  # reproducible
    text = (tmp_path / "c.yaml").read_text().replace("min_images: 2", "min_images: 3")
    (tmp_path / "d.yaml").write_text(text)
    with pytest.raises(CatalogueError, match="embodiment 'a' has 2 images, min_images is 3"):
        load_catalogue(str(tmp_path / "d.yaml"))
    (folder / "b" / "broken.png").write_bytes(b"not a png")
    assert catalogue_main(["--photos", str(folder), "--out", str(tmp_path / "e.yaml"), "--min-images", "2"]) == 2
    assert "broken.png does not decode as an image" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.usefixtures("slurm")
def test_sbatch_prepares_the_shards_of_one_process(world, prepared, tmp_path):
    from tests.test_launch import ENV, _job, _wait_job

    out = tmp_path / "out"
    submit = subprocess.run(
        ["sbatch", "--parsable", "--job-name=xembody-prepare-test", "--gpus-per-node=0", "--cpus-per-task=2",
         "--time=10", f"--output={tmp_path}/%x-%j.out", "launch/slurm/prepare.sbatch", *ph2d_args(world, out)],
        cwd=ROOT, env=dict(ENV, PROCS_PER_NODE="2"), capture_output=True, text=True, check=True)
    job_id = submit.stdout.strip().split(";")[0]
    try:
        job = _wait_job(job_id, lambda j: j.get("JobState") in ("COMPLETED", "FAILED", "CANCELLED", "TIMEOUT"), "end")
    finally:
        subprocess.run(["scancel", job_id], capture_output=True)
    log = (tmp_path / f"xembody-prepare-test-{job_id}.out").read_text(errors="replace")
    assert job["JobState"] == "COMPLETED", (_job(job_id), log[-4000:])
    assert "2 node(s)" not in log and "1 node(s) x 2 processes" in log
    assert tars(out / "trajectories") == tars(prepared / "trajectories")


def test_the_example_catalogue_reads_once_its_images_exist(tmp_path):
    example = ROOT / "configs" / "embodiments" / "ph2d.example.yaml"
    copy = tmp_path / "ph2d.yaml"
    copy.write_text(example.read_text())
    with pytest.raises(CatalogueError, match="does not exist"):
        load_catalogue(str(copy))  # the placeholders do not ship
    for line in example.read_text().splitlines():
        if line.strip().startswith("- file:"):
            path = tmp_path / line.split("file:")[1].split("#")[0].strip()
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), np.full((8, 8, 3), 100, np.uint8))
    catalogue = load_catalogue(str(copy))
    assert catalogue.required and {k: len(v) for k, v in catalogue.images.items()} == {"human_zed": 3, "h1_inspire": 3}


def test_bad_usage_is_one_line_and_exit_2_before_any_stage(tmp_path, capsys):
    raw = tmp_path / "raw"
    layouts.write_ph2d(tmp_path / "raw" / "cup" / "processed_episode_0.hdf5", n=12, embodiment="human_zed")
    empty = tmp_path / "empty"
    empty.mkdir()
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    (theirs / "notes.txt").write_text("mine")
    for argv, words in ((["ph2d", "--raw", str(tmp_path / "none"), "--out", str(tmp_path / "o")], "is not a directory"),
                        (["ph2d", "--raw", str(empty), "--out", str(tmp_path / "o")], "no episodes under --raw"),
                        (["ph2d", "--raw", str(raw), "--out", str(tmp_path / "o"), "--precompute", "no.yaml"],
                         "--precompute 'no.yaml' does not exist"),
                        (["ph2d", "--raw", str(raw), "--out", str(tmp_path / "o"), "--bogus"], "unrecognised"),
                        (["ph2d", "--raw", str(raw), "--out", str(theirs)], "not written by data.prepare")):
        assert prepare_main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], err
    assert not (tmp_path / "o").exists() and sorted(p.name for p in theirs.iterdir()) == ["notes.txt"]


# --- every mistake caught before the hours ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def real_size_raw(tmp_path_factory):
    """A PH2D folder of real size: 2000 episodes of 900 frames (30 s at 30 Hz) at PH2D's 320x240 per eye, JPEG
    quality 50 -- one episode written, hard-linked 2000 times."""
    root = tmp_path_factory.mktemp("ph2d-real-size")
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 256, (240 + 900, 320, 3), np.uint8)
    one = root / "one.hdf5"
    layouts.write_ph2d(one, n=900, embodiment="human_zed", frame=lambda i: texture[i:i + 240])
    for i in range(2000):
        task = root / "raw" / f"task_{i % 20:02d}"
        task.mkdir(parents=True, exist_ok=True)
        os.link(one, task / f"processed_episode_{i}.hdf5")
    return root / "raw"


@pytest.mark.parametrize("extra, says", [
    ([], "camera.intrinsics: not set, and PH2D stores no intrinsics: set the 3x3 K of its clips as stored, 320x240 "
         "(after --height native;"),
    (["--height", "120", "camera.intrinsics=[[260,0,160],[0,260,120],[0,0,1]]"],
     "camera.intrinsics: principal point (160, 120) is not near the centre of the 160x120 clips (the stored size, "
     "after --height): K must be for that size, where the wrists are projected; it looks written for 320x240 frames: "
     "scale its first two rows by 0.5"),
    (["camera.intrinsics=[[2600,0,160],[0,2600,120],[0,0,1]]"], "camera.intrinsics: fx 2600 gives the 320x240 clips"),
    (["camera.intrinsic=[[260,0,160],[0,260,120],[0,0,1]]"], "camera.intrinsic"),
    (["camera.intrinsics=[[260,0],[0,260]]"], "camera.intrinsics: expected a 3x3 matrix"),
    (["camera.intrinsics=[[260,0,160],[0,260,120],[0,0,1]]", "detection.model=/models/nowhere"], "detection.model"),
    (["camera.intrinsics=[[260,0,160],[0,260,120],[0,0,1]]", "--precompute", str(ROOT / "configs" / "demo.yaml"),
      "--precompute-set", "data.batch_size=0"], "data.batch_size"),
])
def test_prepare_refuses_a_mistake_before_ingest_in_seconds_on_a_real_size_raw_folder(real_size_raw, world, tmp_path,
                                                                                      capsys, extra, says):
    _, models = world
    out = tmp_path / "out"
    t0 = time.perf_counter()
    assert prepare_main(["ph2d", "--raw", str(real_size_raw), "--out", str(out), *models, *extra]) == 2
    elapsed = time.perf_counter() - t0
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("error: python -m data.prepare ph2d: ") and says in line, line
    assert elapsed < 5, f"{elapsed:.1f} s"
    assert not out.exists()  # no ingest, nothing written


def _off_frame(n, seed):
    """Wrists 5 m to the side at 0.5 m depth: off any plausible frame."""
    _, rot, dist = layouts.ph2d_poses(n, seed)
    return np.tile([5.0, 0.0, 0.5], (n, 2, 1)), rot, dist


def test_a_stage_that_fails_every_clip_stops_at_the_first_ones_with_the_cause_and_writes_the_report(world, tmp_path,
                                                                                                    capsys):
    root, models = world
    raw = tmp_path / "raw"
    for i in range(3):
        layouts.write_ph2d(raw / "cup" / f"processed_episode_{i}.hdf5", n=23, seed=i, embodiment="human_zed",
                           description="pick up the cup", poses=_off_frame, frame=textured)
    out = tmp_path / "out"
    permissive = [p for p in PERMISSIVE if not p.startswith("camera.min_anchors")]
    assert prepare_main(["ph2d", "--raw", str(raw), "--out", str(out), "--frames", str(FRAMES), "--image-size", "32",
                         *models, *permissive, K_PH2D, "run.give_up_after=2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    (first,) = [x for x in err if x.startswith("error: ")]
    assert first.startswith("error: data.trajectories: the first 2 clips of rank 0 all failed: depth: 0 hand anchors "
                            "in view, need 3 for the metric scale; likely cause: the wrists project outside the frame")
    assert "the intrinsics are likely wrong (K must be for the clips as stored, 64x48" in first
    assert err[-1].startswith("data.prepare: stage trajectories ended with exit status 2;")
    report = json.loads((out / REPORT).read_text())
    assert report["outcome"]["status"] == 2 and report["outcome"]["stage"] == "trajectories"
    assert report["stages"]["ingest"]["clips_out"] == 6 and report["provenance"] is None
    t = report["stages"]["trajectories"]
    assert (t["clips_processed"], t["ok"], t["merged"]) == (2, 0, False)
    assert list(t["reasons"]) == ["depth: # hand anchors in view, need # for the metric scale"]


def test_egodex_ingest_counts_empty_masks_and_stops_when_the_first_clips_are_all_empty(world, tmp_path, capsys):
    import h5py

    raw = tmp_path / "egodex"
    for i in range(2):
        h5 = raw / "part1" / "fold_towel" / f"{i}.hdf5"
        layouts.write_egodex(h5, n=23, seed=i, attrs={"description": "fold the towel in half"})
        with h5py.File(h5, "r+") as f:  # a focal length that throws the hands off the 64x48 frame
            f["camera/intrinsic"][...] = np.array([[4000, 0, 32], [0, 4000, 24], [0, 0, 1]], np.float32)
    args = ["egodex", "--input", str(raw), "--frames", str(FRAMES), "--image-size", "32"]
    assert ingest_main([*args, "--out", str(tmp_path / "stopped"), "--give-up-after", "2"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("error: python -m data.ingest egodex: the first 2 clips all have an empty agent mask (the "
                           "projected hand joints fall outside the frame): the episodes' intrinsics")
    assert not (tmp_path / "stopped" / "manifest.json").exists()
    assert ingest_main([*args, "--out", str(tmp_path / "all"), "--give-up-after", "0"]) == 0
    assert "warning: 4 of 4 clips have an empty agent mask" in capsys.readouterr().err
    manifest = json.loads((tmp_path / "all" / "manifest.json").read_text())
    assert manifest["counts"]["empty_masks"] == 4
    per = survey(list_shards(str(tmp_path / "all"))).to_dict()["per_embodiment"]["human"]
    assert per["empty_masks"] == 4 and per["mask_coverage"]["max"] == 0.0
    # prepare refuses that camera before ingest: its field of view, not its masks.
    out = tmp_path / "prepared"
    assert prepare_main(["egodex", "--raw", str(raw), "--out", str(out), "--frames", str(FRAMES), *world[1]]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "0.hdf5: camera/intrinsic: fx 4000 gives the 64x48 video a horizontal field of view of 1 degrees" in line
    assert not out.exists()
