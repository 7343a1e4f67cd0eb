"""vitrina batch: a catalogue of three tiny synthetic products (one with too few photos) on a local Ray
instance of 2 CPUs. Ctrl-C stops the batch and a rerun continues; a worker killed mid-product is retried
by Ray and resumes from the chain's records; a rerun of the finished batch redoes nothing. Plus the
catalogue's validation, which needs no Ray."""
import dataclasses
import json
import os
import re
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from vitrina.batch import PRODUCTS, RUNNING, BatchConfig, BatchDisplay, read_catalogue, render_catalogue_html, \
    run_catalogue
from vitrina.cli import main
from vitrina.errors import VitrinaError
from vitrina.pipeline import LOG, STATE, tiny_demo_config
from vitrina.synth import SynthConfig, render_static

# the smallest photos SfM still places all of (at 160x120 it places 2 of 20)
PHOTOS = {"watch": ("watch", 20), "bottle": ("bottle", 20), "few": ("box", 3)}
WAIT_S = 240  # bound on every wait for a worker's progress


def write_photos(folder: Path, product: str, n: int) -> None:
    folder.mkdir(parents=True)
    for k, image in enumerate(render_static(SynthConfig(product=product, width=200, height=150, n_views=n)).images):
        Image.fromarray(np.round(np.clip(image, 0, 1) * 255).astype(np.uint8)).save(folder / f"photo_{k:02d}.png")


def config(**kw) -> BatchConfig:
    """The tiny demo's chain, trained for 240 steps instead of 80: the Ctrl-C below must land between the
    grid's last growth and the end of training, a window that 80 steps on an idle machine can close
    before the batch's cancel reaches the worker."""
    run = tiny_demo_config().run
    run = dataclasses.replace(run, train=dataclasses.replace(run.train, max_steps=240, occupancy_warmup=120,
                                                             occupancy_every=60))
    return BatchConfig(cpus_per_product=1, local_cpus=2, max_retries=2, run=run, **kw)


def product_log(out: Path, name: str) -> str:
    path = out / PRODUCTS / name / LOG
    return path.read_text() if path.exists() else ""


class CtrlCWhenTraining(BatchDisplay):
    """The batch's display, pressing Ctrl-C once the watch's training has logged step 100 of 240: past the
    grid's last growth (at 0.4 of the steps, step 96), as an interrupt inside a growth saves a field that
    the resume refuses (the trainer's, not the batch's)."""

    def update(self, counts, running, eta):
        super().update(counts, running, eta)
        if re.search(r"step (1\d\d|2[0-3]\d), PSNR", product_log(self.out, "watch")):
            raise KeyboardInterrupt


def kill_when_training(out: Path, name: str, killed: dict) -> None:
    """SIGKILL the Ray worker that runs ``name`` once this batch's chain of it starts training (the pid
    from running/<name>.json); ``killed`` gets the pid and how much of the product's log came before."""
    before = len(product_log(out, name))
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        marker = out / RUNNING / f"{name}.json"
        log = product_log(out, name)
        if marker.exists() and "train: start" in log[before:]:
            killed["pid"] = json.loads(marker.read_text())["pid"]
            os.kill(killed["pid"], signal.SIGKILL)
            killed["log_at_kill"] = len(product_log(out, name))
            return
        time.sleep(0.1)


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    """The catalogue stopped by Ctrl-C, then run to the end while one worker is killed, then run again."""
    root = tmp_path_factory.mktemp("batch")
    catalogue, out = root / "catalogue", root / "out"
    for name, (product, n) in PHOTOS.items():
        write_photos(catalogue / name, product, n)
    import ray

    with pytest.raises(VitrinaError, match="interrupted: .* run the same command again") as stopped:
        run_catalogue(catalogue, out, config(cancel_wait_s=60), log=CtrlCWhenTraining(out))
    assert not ray.is_initialized()  # the batch's own local instance is shut down
    after_stop = json.loads((out / "catalogue.json").read_text())
    killed: dict = {}
    killer = threading.Thread(target=kill_when_training, args=(out, "watch", killed), daemon=True)
    killer.start()
    summary = run_catalogue(catalogue, out, config())
    killer.join(timeout=5)
    finished = {name: {f: (out / PRODUCTS / name / f).stat().st_mtime_ns for f in (STATE, "asset.vitrina")}
                for name in ("watch", "bottle")}
    again = run_catalogue(catalogue, out, config())
    return {"out": out, "stopped": str(stopped.value), "after_stop": after_stop, "killed": killed,
            "summary": summary, "finished": finished, "again": again}


def rows(summary: dict) -> dict:
    return {row["name"]: row for row in summary["products"]}


def test_two_products_done_one_failed_with_its_reason(batch):
    out, summary = batch["out"], batch["summary"]
    by_name = rows(summary)
    assert list(by_name) == ["bottle", "few", "watch"]  # every product of the catalogue, in its order
    assert summary["counts"]["done"] == 2 and summary["counts"]["failed"] == 1
    few = by_name["few"]
    assert few["status"] == "failed" and "stage process failed" in few["reason"] and "at least 8" in few["reason"]
    for name in ("watch", "bottle"):
        row = by_name[name]
        report = json.loads((out / row["folder"] / "report.json").read_text())
        assert row["status"] == "done" and row["reason"] is None
        # held-out numbers are the product's own report's, well above a blank guess
        assert row["field_psnr"] == report["held_out"]["field"]["psnr"] and row["field_psnr"] > 14.0
        assert row["asset_psnr"] == report["held_out"]["asset"]["psnr"] and row["asset_psnr"] > 14.0
        assert 0.2 < row["field_ssim"] <= 1 and 0.2 < row["asset_ssim"] <= 1
        assert row["asset_bytes"] == (out / row["folder"] / "asset.vitrina").stat().st_size > 0
        assert row["seconds"] > 0 and row["task"]["chain_s"] > 0 and row["task"]["queued_s"] >= 0
        assert row["task"]["threads"] == {"torch": 1, "numba": 1}  # --cpus-per-product 1
        with Image.open(out / row["thumbnail"]) as thumb:
            assert thumb.width == 160
        assert (out / row["report"]).exists()
    html = (out / "catalogue.html").read_text()
    assert html.count("<tr>") == 4 and "at least 8" in html and "products/watch/report.html" in html
    assert f"{by_name['watch']['field_psnr']:.2f}" in html
    assert not list((out / RUNNING).iterdir())  # every task removed its running record


def test_ctrl_c_stops_the_batch_and_a_rerun_continues(batch):
    assert "stopped" in batch["stopped"] and "products done" in batch["stopped"]
    assert rows(batch["after_stop"])["watch"]["status"] == "stopped"
    log = product_log(batch["out"], "watch")
    # the cancelled chain wrote its training checkpoint; the next batch's chain went on from it
    assert log.count("process: start") == 1 and log.count("process: skipped") >= 1
    assert "resuming the interrupted training from its last checkpoint" in log
    assert rows(batch["summary"])["watch"]["status"] == "done"


def test_a_killed_worker_is_retried_and_resumes(batch):
    killed = batch["killed"]
    assert killed, f"the watch's chain never reached training within {WAIT_S} s"
    watch = rows(batch["summary"])["watch"]
    assert watch["status"] == "done" and watch["task"]["pid"] != killed["pid"]  # Ray's retry, in another worker
    retry = product_log(batch["out"], "watch")[killed["log_at_kill"]:]
    # the retry went on from the chain's records: its finished stage skipped, the training resumed
    assert "process: skipped" in retry and "process: start" not in retry and "report: start" in retry


def test_a_rerun_redoes_no_finished_product(batch):
    out, again = batch["out"], rows(batch["again"])
    for name, mtimes in batch["finished"].items():
        assert again[name]["status"] == "done" and again[name]["finished_earlier"]
        assert {f: (out / PRODUCTS / name / f).stat().st_mtime_ns for f in mtimes} == mtimes
        assert again[name]["field_psnr"] == rows(batch["summary"])[name]["field_psnr"]
    assert again["few"]["status"] == "failed" and batch["again"]["counts"] == {
        "done": 2, "running": 0, "queued": 0, "failed": 1, "stopped": 0, "earlier": 2}


# ---- the catalogue's validation: one line each, no Ray ------------------------------------------------
def photos_folder(path: Path) -> Path:
    path.mkdir(parents=True)
    (path / "photo_00.png").write_bytes(b"")
    return path


@pytest.mark.parametrize("rows_text, message", [
    ("name,source\nmug,{p}\nmug,{p}\n", "line 3: product name 'mug' is also catalogue.csv line 2"),
    ("mug,{p}\nMUG,{p}\n", "is also catalogue.csv line 1"),
    ("../escape,{p}\n", "line 1: product name '../escape' cannot be a folder name"),
    (".hidden,{p}\n", "cannot be a folder name"),
    ("a/b,{p}\n", "cannot be a folder name"),
    ("mug,missing/photos\n", "line 1: source .*missing/photos does not exist"),
    ("mug\n", "line 1: 1 fields; expected name,source"),
    ("mug,{p},pico4,5,extra\n", "line 1: 5 fields"),
    ("mug,{p},ps5\n", "line 1: preset 'ps5' is unknown"),
    ("mug,{p},pico4,soon\n", "line 1: budget_minutes 'soon' is not a positive number"),
    ("mug,{p},pico4,-1\n", "budget_minutes '-1' is not a positive number"),
    (",{p}\n", "line 1: the name is empty"),
    ("# nothing but a comment\n", "lists no products"),
])
def test_bad_csv_rows_are_one_line_each(tmp_path, rows_text, message):
    photos_folder(tmp_path / "photos")
    csv_path = tmp_path / "catalogue.csv"
    csv_path.write_text(rows_text.format(p="photos"))
    with pytest.raises(VitrinaError, match=message):
        read_catalogue(csv_path)


def test_csv_rows_and_folders_read(tmp_path):
    photos_folder(tmp_path / "photos")
    (tmp_path / "clip.mp4").write_bytes(b"")
    csv_path = tmp_path / "catalogue.csv"
    csv_path.write_text("name,source,preset,budget_minutes\nmug,photos\n\nvase,clip.mp4,quest2,2.5\n")
    mug, vase = read_catalogue(csv_path)
    assert (mug.name, mug.source, mug.preset, mug.budget_minutes) == ("mug", tmp_path / "photos", None, None)
    assert (vase.source, vase.preset, vase.budget_minutes) == (tmp_path / "clip.mp4", "quest2", 2.5)
    shoots = tmp_path / "shoots"
    photos_folder(shoots / "mug")
    (shoots / "vase").mkdir()
    (shoots / "vase" / "walk.mov").write_bytes(b"")  # a folder holding one video is that video
    (shoots / "lamp.mp4").write_bytes(b"")
    (shoots / "notes.txt").write_text("not a product")
    (shoots / ".DS_Store").write_bytes(b"")
    assert [(p.name, p.source.name) for p in read_catalogue(shoots)] == [
        ("lamp", "lamp.mp4"), ("mug", "mug"), ("vase", "walk.mov")]
    (shoots / "mug.mp4").write_bytes(b"")  # the same name twice: a folder and a video
    with pytest.raises(VitrinaError, match="product name 'mug' is also"):
        read_catalogue(shoots)


def test_cli_refuses_bad_catalogues_and_outputs_in_one_line(tmp_path, capsys):
    shoots = tmp_path / "shoots"
    photos_folder(shoots / "mug")

    def error_line(*args):
        assert main(["batch", *map(str, args)]) == 1
        err = capsys.readouterr().err
        lines = [line for line in err.splitlines() if line.strip()]
        assert len(lines) == 1 and "Traceback" not in err and lines[0].startswith("vitrina batch: error: "), err
        return lines[0]

    assert "does not exist" in error_line(tmp_path / "missing", "-o", tmp_path / "out")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.txt").write_text("a user's file")
    assert "not a vitrina batch folder" in error_line(shoots, "-o", mine)
    assert (mine / "thesis.txt").read_text() == "a user's file" and len(list(mine.iterdir())) == 1
    assert "overlap" in error_line(shoots, "-o", shoots / "out")
    assert "--cpus-per-product" in error_line(shoots, "-o", tmp_path / "out", "--cpus-per-product", "0")
    assert "--budget-minutes" in error_line(shoots, "-o", tmp_path / "out", "--budget-minutes", "0")
    assert not (tmp_path / "out").exists()  # nothing is written before the checks pass


def test_catalogue_page_escapes_user_names():
    row = {"name": "Tom & Jerry's <mug>", "status": "failed", "reason": "stage process failed: <b>", "thumbnail": None,
           "field_psnr": None, "field_ssim": None, "asset_psnr": None, "asset_ssim": None, "asset_bytes": None,
           "seconds": None, "report": "products/Tom & Jerry's/report.html", "publish": None}
    page = render_catalogue_html({"catalogue": "/x/<shoots>", "updated": "now", "products": [row],
                                  "counts": {"done": 0, "failed": 1, "stopped": 0, "running": 0, "queued": 0}})
    assert "Tom &amp; Jerry&#x27;s &lt;mug&gt;" in page and "&lt;b&gt;" in page and "/x/&lt;shoots&gt;" in page
    assert "href='products/Tom%20%26%20Jerry%27s/report.html'" in page
    assert "<mug>" not in page and "<b>" not in page
