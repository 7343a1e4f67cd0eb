"""Outputs are safe by construction (vitrina.outputs), interrupts tell the truth (vitrina.interrupts,
checkpoints), and work that grows with a request is bounded first (vitrina.memory): the rows of the
reliability issue's table, each ending in one line, a non-zero exit and every user file untouched."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from _fields import textured_field
from vitrina.cli import main
from vitrina.errors import VitrinaError
from vitrina.memory import parse_size
from vitrina.outputs import MARKER, check_file, check_folder, folder_kind, make_folder
from vitrina.train import TrainConfig, Trainer
from vitrina.checkpoint import save_field
from vitrina.train.run import train_run

SMALL = dict(max_steps=60, budget_minutes=5, rays_per_step=1024, resolution_schedule=((0.0, 32), (0.5, 48)),
             log_every=10, occupancy_warmup=20, occupancy_every=20)
VITRINA = [sys.executable, "-m", "vitrina"]


def one_error_line(capsys) -> str:
    """The single stderr line of a failed verb (and no traceback)."""
    err = capsys.readouterr().err
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert "Traceback" not in err and len(lines) == 1 and "error" in lines[0], err
    return lines[0]


def user_folder(path: Path) -> dict:
    """A folder of a user's files; returns their contents, to compare after."""
    path.mkdir(parents=True, exist_ok=True)
    (path / "thesis.txt").write_text("four years of work")
    (path / "photo.jpg").write_bytes(b"\xff\xd8 not really")
    return snapshot(path)


def snapshot(path: Path) -> dict:
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def run_and_asset(tmp_path_factory):
    """A field saved as a run folder, and its tiny bake."""
    root = tmp_path_factory.mktemp("baked")
    run = root / "run"
    make_folder(run, "run")
    save_field(run / "checkpoints" / "field.pt", textured_field(24), None, {"background": torch.ones(3)})
    asset = root / "scene.vitrina"
    assert main(["bake", str(run), "-o", str(asset), "--preset", "quest2", "--resolution", "32", "--levels", "2",
                 "--samples", "1"]) == 0
    return run, asset


# ---- the folder rules ------------------------------------------------------------------------------------

def test_overwrite_replaces_only_vitrinas_own_folder_of_the_same_kind(tmp_path, monkeypatch):
    mine = tmp_path / "mine"
    before = user_folder(mine)
    with pytest.raises(VitrinaError, match="exists"):
        check_folder(mine, "run")
    with pytest.raises(VitrinaError, match="not a folder vitrina wrote"):
        check_folder(mine, "run", overwrite=True)
    run = make_folder(tmp_path / "run", "run")
    assert folder_kind(run) == "run" and json.loads((run / MARKER).read_text())["kind"] == "run"
    (run / "config.json").write_text("{}")
    assert check_folder(run, "run", overwrite=True) == run
    with pytest.raises(VitrinaError, match="vitrina run folder, not a scene"):
        check_folder(run, "scene", overwrite=True)
    (run / "notes.txt").write_text("a user's note in a run folder")
    with pytest.raises(VitrinaError, match="notes.txt"):
        check_folder(run, "run", overwrite=True)
    # never the current folder, one above it, or one holding an input, even when it is vitrina's
    (run / "notes.txt").unlink()
    monkeypatch.chdir(run)
    with pytest.raises(VitrinaError, match="current folder"):
        check_folder(Path("."), "run", overwrite=True)
    monkeypatch.chdir(tmp_path)
    (run / "renders").mkdir()
    with pytest.raises(VitrinaError, match="holds the input"):
        check_folder(run, "run", overwrite=True, inputs=[run / "renders"])
    assert snapshot(mine) == before


def test_folders_from_before_the_marker_are_known_by_their_files(tmp_path):
    legacy = tmp_path / "old_run"
    legacy.mkdir()
    (legacy / "config.json").write_text(json.dumps({"data": "x", "train": {}}))
    (legacy / "checkpoints").mkdir()
    assert folder_kind(legacy) == "run"
    (legacy / "config.json").write_text(json.dumps({"something": "else"}))  # a user's config.json
    assert folder_kind(legacy) is None


def test_file_outputs_refuse_existing_files_and_wrong_names(tmp_path):
    thesis = tmp_path / "thesis.vitrina"
    thesis.write_text("not an asset")
    with pytest.raises(VitrinaError, match="exists"):
        check_file(thesis, (".vitrina",))
    with pytest.raises(VitrinaError, match="not a file vitrina wrote"):
        check_file(thesis, (".vitrina",), overwrite=True)
    with pytest.raises(VitrinaError, match="ending in .vitrina"):
        check_file(tmp_path / "thesis.txt", (".vitrina",), overwrite=True)
    (tmp_path / "folder.vitrina").mkdir()
    with pytest.raises(VitrinaError, match="is a folder"):
        check_file(tmp_path / "folder.vitrina", (".vitrina",))
    assert thesis.read_text() == "not an asset"


def test_impossible_outputs_fail_at_once(tmp_path):
    (tmp_path / "some_file").write_text("x")
    for bad in (tmp_path / "some_file" / "x", Path("/sys/vitrina-x"), Path("/proc/vitrina-x")):
        with pytest.raises(VitrinaError, match="choose another path|is a file"):
            check_folder(bad, "scene")
    if os.geteuid() != 0:  # root writes anywhere; a read-only folder is a user's refusal only
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        with pytest.raises(VitrinaError, match="cannot write"):
            check_folder(ro / "out", "scene")


# ---- the verbs -------------------------------------------------------------------------------------------

def test_train_bad_data_with_overwrite_leaves_the_users_folder(tmp_path, capsys, monkeypatch):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "transforms.json").write_text("[1, 2, 3]")
    mine = tmp_path / "my_folder"
    before = user_folder(mine)
    assert main(["train", str(bad), "-o", str(mine), "--overwrite"]) == 1
    assert "not a folder vitrina wrote" in one_error_line(capsys)
    assert snapshot(mine) == before
    monkeypatch.chdir(mine)  # -o . inside the user's folder
    assert main(["train", str(bad), "-o", ".", "--overwrite"]) == 1
    one_error_line(capsys)
    assert snapshot(mine) == before
    # a run vitrina wrote is replaced only after the data has been read: bad data leaves it whole
    run = make_folder(tmp_path / "run", "run")
    (run / "config.json").write_text(json.dumps({"data": "x", "train": {}}))
    kept = snapshot(run)
    assert main(["train", str(bad), "-o", str(run), "--overwrite"]) == 1
    one_error_line(capsys)
    assert snapshot(run) == kept


def test_process_refuses_a_users_folder_and_impossible_outputs_before_sfm(data_dir, tmp_path, capsys):
    photos = data_dir / "llff_fern" / "images_8"
    mine = tmp_path / "my_folder"
    before = user_folder(mine)
    assert main(["process", str(photos), "-o", str(mine), "--overwrite"]) == 1
    assert "not a folder vitrina wrote" in one_error_line(capsys)
    assert snapshot(mine) == before
    (tmp_path / "some_file").write_text("x")
    for out in (tmp_path / "some_file" / "x", Path("/sys/vitrina-x")):
        start = time.perf_counter()
        assert main(["process", str(photos), "-o", str(out)]) == 1
        one_error_line(capsys)
        assert time.perf_counter() - start < 2.0  # before any photo is read, let alone SfM


def test_bake_refuses_existing_files_and_folders_before_baking(run_and_asset, tmp_path, capsys):
    run, asset = run_and_asset
    thesis = tmp_path / "thesis.txt"
    thesis.write_text("four years of work")
    for out, flags in ((thesis, []), (thesis, ["--overwrite"]), (tmp_path, []),
                       (tmp_path / "thesis.vitrina", ["--overwrite"])):
        if out.name == "thesis.vitrina":
            out.write_text("a user's file that happens to end in .vitrina")
        start = time.perf_counter()
        assert main(["bake", str(run), "-o", str(out), "--resolution", "32", *flags]) == 1
        one_error_line(capsys)
        assert time.perf_counter() - start < 2.0
    assert thesis.read_text() == "four years of work"
    again = tmp_path / "again.vitrina"
    again.write_bytes(asset.read_bytes())  # vitrina's own asset: --overwrite replaces it
    assert main(["bake", str(run), "-o", str(again), "--resolution", "32", "--levels", "2", "--samples", "1"]) == 1
    one_error_line(capsys)
    assert main(["bake", str(run), "-o", str(again), "--resolution", "32", "--levels", "2", "--samples", "1",
                 "--overwrite"]) == 0
    capsys.readouterr()
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]


def test_render_options_and_sizes_are_bounded(run_and_asset, tmp_path, capsys):
    _, asset = run_and_asset
    out = str(tmp_path / "frames")
    for flags in (["--step-ratio", "0"], ["--step-ratio", "-1"], ["--step-ratio", "nan"], ["--step-ratio", "inf"],
                  ["--size", "100000x100000"], ["--size", "0x10"], ["--fps", "0"], ["--max-memory", "lots"]):
        assert main(["render", str(asset), "--orbit", "1", "-o", out, *flags]) == 1, flags
        one_error_line(capsys)
    # 16384 x 16384 fits the size rule; its buffers (~17 GB) do not fit 1 GB: refused with the figure
    assert main(["render", str(asset), "--orbit", "1", "--size", "16384x16384", "--max-memory", "1G", "-o", out]) == 1
    line = one_error_line(capsys)
    assert "GB of memory" in line and "1.0 GB allowed" in line
    assert not Path(out).exists()
    assert main(["render", str(asset), "--orbit", "2", "--size", "24x16", "-o", out]) == 0
    capsys.readouterr()
    assert main(["render", str(asset), "--orbit", "2", "--size", "24x16", "-o", out]) == 1  # exists
    one_error_line(capsys)
    assert main(["render", str(asset), "--orbit", "2", "--size", "24x16", "-o", out, "--overwrite"]) == 0
    capsys.readouterr()


def test_export_estimates_its_volume_before_making_it(run_and_asset, tmp_path, capsys):
    run, asset = run_and_asset
    for source in (asset, run):
        assert main(["export", str(source), "-o", str(tmp_path / "x.glb"), "--max-memory", "64K"]) == 1
        assert "kB allowed" in one_error_line(capsys)
    glb = tmp_path / "ok.glb"
    assert main(["export", str(asset), "-o", str(glb), "--faces", "200"]) == 0
    capsys.readouterr()
    assert main(["export", str(asset), "-o", str(glb), "--faces", "200", "--overwrite"]) == 0  # vitrina's GLB
    capsys.readouterr()
    ply = tmp_path / "points.ply"
    assert main(["export", str(asset), "-o", str(ply)]) == 0
    assert main(["export", str(asset), "-o", str(ply), "--overwrite"]) == 0  # vitrina's PLY
    capsys.readouterr()


def test_memory_sizes_parse():
    assert parse_size("8G") == 8 * 2 ** 30 and parse_size("512M") == 512 * 2 ** 20 and parse_size("1.5GB") == 3 * 2 ** 29
    assert parse_size("2000") == 2000 and parse_size(None) > 0
    for bad in ("", "-1G", "0", "many", "1X"):
        with pytest.raises(VitrinaError):
            parse_size(bad)


# ---- interrupts ------------------------------------------------------------------------------------------

def _interrupt(monkeypatch, at_step: int, fail_save: str) -> None:
    """Ctrl-C at ``at_step``; the checkpoint written on the way out is interrupted too (a second Ctrl-C)
    inside ``torch.save`` of ``fail_save``, after part of the file is on disk."""
    interrupted = []
    original_step, original_save = Trainer.train_step, torch.save

    def step(self, *args):
        if self.step == at_step:
            interrupted.append(True)
            raise KeyboardInterrupt
        return original_step(self, *args)

    def save(obj, path, *args, **kwargs):
        if interrupted and fail_save in Path(path).name:
            Path(path).write_bytes(b"half a checkpoint")
            raise KeyboardInterrupt
        return original_save(obj, path, *args, **kwargs)

    monkeypatch.setattr(Trainer, "train_step", step)
    monkeypatch.setattr(torch, "save", save)


def test_second_ctrl_c_during_the_checkpoint_keeps_the_previous_one_and_says_so(data_dir, tmp_path, monkeypatch):
    data, run = data_dir / "dnerf_lego_tiny", tmp_path / "run"
    _interrupt(monkeypatch, 35, "trainer.pt")
    with pytest.raises(VitrinaError, match="interrupted at step 35; checkpoint not saved.*step 30 is kept") as info:
        train_run(data, run, TrainConfig(**SMALL), train_views="0:50:5", checkpoint_every=10, log=lambda *_: None)
    assert "--resume" in str(info.value)
    monkeypatch.undo()
    checkpoints = run / "checkpoints"
    assert sorted(p.name for p in checkpoints.iterdir()) == ["field.pt", "trainer.pt"]  # no temp file left
    assert torch.load(checkpoints / "trainer.pt", weights_only=False)["step"] == 30
    assert torch.load(checkpoints / "field.pt", weights_only=True)["extra"]["step"] == 30  # the pair agrees
    summary = train_run(data, run, TrainConfig(**SMALL), resume=True, log=lambda *_: None)
    assert summary["steps"] == 60


def test_resume_without_a_checkpoint_says_so(data_dir, tmp_path, monkeypatch, capsys):
    data, run = data_dir / "dnerf_lego_tiny", tmp_path / "run"
    _interrupt(monkeypatch, 5, "field.pt")
    with pytest.raises(VitrinaError, match="before any checkpoint was written; start again with .*--overwrite"):
        train_run(data, run, TrainConfig(**SMALL), train_views="0:50:5", checkpoint_every=10, log=lambda *_: None)
    assert list((run / "checkpoints").iterdir()) == []
    assert main(["train", str(data), "-o", str(run), "--resume"]) == 1
    assert "nothing to resume" in one_error_line(capsys)
    assert main(["train", str(data), "-o", str(tmp_path / "never"), "--resume"]) == 1
    assert "does not exist" in one_error_line(capsys)


def test_ctrl_c_during_a_growth_checkpoints_the_grown_grid(data_dir, tmp_path, monkeypatch):
    """A Ctrl-C that arrives while the grid is being resampled takes effect once it is whole: the
    checkpoint then holds the grown grid and resumes."""
    from vitrina.train.schedule import Growth

    data, run = data_dir / "dnerf_lego_tiny", tmp_path / "run"
    original = Growth.grow

    def grow(self, trainer, resolution):
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C as the growth starts
        original(self, trainer, resolution)

    monkeypatch.setattr(Growth, "grow", grow)
    with pytest.raises(VitrinaError, match="interrupted at step 30; checkpoint saved"):
        train_run(data, run, TrainConfig(**SMALL), train_views="0:50:5", log=lambda *_: None)
    monkeypatch.undo()
    assert torch.load(run / "checkpoints" / "field.pt", weights_only=True)["resolution"] == 48
    assert train_run(data, run, TrainConfig(**SMALL), resume=True, log=lambda *_: None)["steps"] == 60


def _wait_for(process, text: str, timeout: float = 120.0) -> str:
    """Read ``process``'s stderr until a line holds ``text``; returns what was read."""
    seen = ""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        if not line and process.poll() is not None:
            break
        seen += line
        if text in line:
            return seen
    pytest.fail(f"no {text!r} from the process; it printed: {seen}")


def test_sigterm_ends_training_as_ctrl_c_does(data_dir, tmp_path):
    """``kill`` mid-training: a checkpoint, one line, a non-zero exit; no native stack dump even with
    pycolmap (whose glog installs one) imported."""
    run = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    process = subprocess.Popen([*VITRINA, "train", str(data_dir / "dnerf_lego_tiny"), "-o", str(run),
                                "--train-views", "0:50:5", "--checkpoint-every", "10", "--max-steps", "100000"],
                               stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    try:
        _wait_for(process, "step ")
        process.send_signal(signal.SIGTERM)
        out, err = process.communicate(timeout=120)
    finally:
        process.kill()
    assert process.returncode == 1, err
    assert "interrupted at step" in err and "checkpoint saved" in err and "--resume" in err
    assert "stack trace" not in err and "Traceback" not in err and "SIGTERM" not in err
    assert (run / "checkpoints" / "trainer.pt").exists()
    assert not [p for p in (run / "checkpoints").iterdir() if "tmp" in p.name]


def test_sigterm_during_sfm_is_one_line_not_a_stack_dump(data_dir, tmp_path):
    process = subprocess.Popen([*VITRINA, "process", str(data_dir / "llff_fern" / "images_8"), "-o",
                                str(tmp_path / "scene")], stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                               env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        _wait_for(process, "intake")
        time.sleep(1.0)
        process.send_signal(signal.SIGTERM)
        out, err = process.communicate(timeout=120)
    finally:
        process.kill()
    assert process.returncode == 130, err
    assert "interrupted" in err.strip().splitlines()[-1]
    assert "stack trace" not in err and "*** " not in err and "Traceback" not in err
    assert not (tmp_path / "scene").exists() and not list(tmp_path.iterdir())  # no staging folder left


def test_sigterm_stops_the_viewer_cleanly(run_and_asset):
    _, asset = run_and_asset
    process = subprocess.Popen([*VITRINA, "view", str(asset), "--no-open", "--port", "0"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        deadline = time.monotonic() + 60
        while "http://" not in process.stdout.readline() and time.monotonic() < deadline:
            assert process.poll() is None, process.stderr.read()
        process.send_signal(signal.SIGTERM)
        out, err = process.communicate(timeout=30)
    finally:
        process.kill()
    assert process.returncode == 0 and "stopped" in out, (out, err)
    assert "stack trace" not in err and "Traceback" not in err


def test_chain_force_never_writes_into_a_users_folder(tmp_path, capsys):
    photos = tmp_path / "photos"
    photos.mkdir()
    mine = tmp_path / "busy"
    before = user_folder(mine)
    for flags in ([], ["--force"]):
        assert main(["run", str(photos), "-o", str(mine), *flags]) == 1
        assert "not a vitrina run folder" in one_error_line(capsys)
    assert snapshot(mine) == before


def test_export_and_render_of_a_sparse_giant_refuse_before_allocating(tmp_path, capsys):
    """The reliability table's asset: 2.5 MB declaring a 4096^3 level with 2 bricks at opposite corners.
    Reading it is cheap (views into the file); a dense export of it would be terabytes: refused with the
    figure, by the default limit, before any array is made."""
    import tracemalloc

    from test_asset import sparse_giant
    from vitrina.asset import write_asset

    giant = write_asset(tmp_path / "giant.vitrina", sparse_giant())
    assert giant.stat().st_size < 3 << 20
    tracemalloc.start()
    try:
        assert main(["export", str(giant), "-o", str(tmp_path / "giant.glb")]) == 1
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    line = one_error_line(capsys)
    assert "TB of memory" in line and "4098x4098x4098" in line
    assert peak < 64 << 20, peak
    assert not (tmp_path / "giant.glb").exists()
