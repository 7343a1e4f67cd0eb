"""The whole chain as resumable stages: ``vitrina run`` and ``vitrina demo``.

    from vitrina.pipeline import RunConfig, run_chain, demo, DemoConfig
    run_chain("photos/", "out/", RunConfig(preset="pico4"))     # process -> train -> bake -> presets -> report
    demo("demo/", DemoConfig())                                  # the same on the built-in synthetic scene

Each stage writes into the output folder and records itself in ``OUT/pipeline.json`` when it
finishes; a rerun skips finished stages (``force`` redoes them all) and resumes an interrupted
training from its last checkpoint. The stages call the parts' own entry points
(:func:`vitrina.capture.process`, :func:`vitrina.train.run.train_run`, :func:`vitrina.bake.bake_run`,
:func:`vitrina.report.build_report`); the demo adds the dynamic product clip's stages. Any failure becomes one :class:`StageError` line naming the stage;
the full trace goes to ``OUT/pipeline.log``.

Output folder: ``photos/`` (demo), ``scene/``, ``run/``, ``asset.vitrina`` (the chosen preset),
``presets/<name>.vitrina``, ``clip/`` + ``dynamic_run/`` + ``composition/`` + ``composition.vitrina``
(demo: the scene with the turning product, baked), ``report.html``, ``report.json``, ``report/``, ``pipeline.json``, ``pipeline.log``.
"""
from __future__ import annotations

import json
import os
import shutil
import time
import traceback
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from vitrina.bake import PRESETS, bake_run, preset
from vitrina.capture import CaptureConfig, process
from vitrina.configs import jsonable, to_dict
from vitrina.errors import VitrinaError
from vitrina.report import ReportConfig, build_report
from vitrina.outputs import atomic_text, check_writable, folder_kind, make_folder
from vitrina.synth import SynthConfig
from vitrina.train import TrainConfig

STATE = "pipeline.json"
LOG = "pipeline.log"


class StageError(VitrinaError):
    """A stage failed; the message names it and says how to continue."""


@dataclass
class RunConfig:
    preset: str = "pico4"  # the asset the report evaluates and the viewer shows
    capture: CaptureConfig = field(default_factory=CaptureConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    holdout_every: int = 8  # every 8th registered photo is held out for the report (LLFF's convention)
    size_presets: tuple[str, ...] = tuple(PRESETS)  # baked too, for the report's size-per-preset table
    bake_overrides: dict = field(default_factory=dict)  # BakeConfig fields set on every preset (quick runs)
    report: ReportConfig = field(default_factory=ReportConfig)


@dataclass
class DemoConfig:
    """The built-in demo: a synthetic capture of ``synth.product`` rendered as photos, run through the
    chain; plus the product's dynamic clip (``clip_frames``) when the dynamic parts exist."""

    # the studio set; one ring of 20 photos at 40 degrees, high enough to see the floor's mat round the
    # stand that SfM needs (from 30 degrees and lower the ring's far side does not register)
    # (the clip's light steady, as a studio's is: the turn alone changes it)
    synth: SynthConfig = field(default_factory=lambda: SynthConfig(product="watch", set="studio", width=320,
                                                                   height=240, n_views=20, elevation_deg=40.0,
                                                                   pulse_amount=0.0))
    # the studio's field box: around its SfM points (stand, product, the floor's mat) with a margin that
    # takes in the whole mat; beyond it lies only plain paper, for the environment map. The grid grows
    # sooner and finer than the default: the short budget's steps go to the watch's detail
    run: RunConfig = field(default_factory=lambda: RunConfig(train=TrainConfig(
        budget_minutes=2.5, box="points", box_margin=0.12,
        resolution_schedule=((0.0, 64), (0.1, 112), (0.25, 176), (0.4, 224)))))
    clip_frames: int = 30
    dynamic: bool = True  # train the clip and compose it (when vitrina.train.dynamic / vitrina.compose exist)
    dynamic_budget_minutes: float = 1.5
    dynamic_max_steps: int = 100_000  # (the tests' demo is step-limited: the same run on a loaded machine)


def tiny_demo_config() -> DemoConfig:
    """The demo at test size: small photos, a short training, coarse bakes, a short turntable."""
    train = TrainConfig(max_steps=80, budget_minutes=2.0, rays_per_step=1024, log_every=20,
                        resolution_schedule=((0.0, 32), (0.4, 64)), occupancy_warmup=40, occupancy_every=20)
    run = RunConfig(train=train, bake_overrides={"resolution": 64, "check_views": 2, "check_size": 48},
                    capture=CaptureConfig(max_size=320),
                    report=ReportConfig(max_holdout=2, turntable_frames=6, turntable_size=(96, 112)))
    # the demo's own photos (smaller ones do not register: the studio's texture is the mat's and the stand's)
    return DemoConfig(run=run, clip_frames=12, dynamic_budget_minutes=2.0, dynamic_max_steps=300)


@dataclass
class Stage:
    name: str
    run: Callable[["Chain"], dict]  # does the work, returns what the report and later stages need
    outputs: Callable[["Chain"], list[Path]]  # what must exist for a finished stage to count as done


class Chain:
    """The state of one output folder: its stages, what they returned, the log."""

    def __init__(self, source: Path, out: Path, config: RunConfig, stages: list[Stage], force: bool, log):
        self.source, self.out, self.config, self.stages, self.log = Path(source), Path(out), config, stages, log
        self.scene, self.run_dir, self.asset = self.out / "scene", self.out / "run", self.out / "asset.vitrina"
        self.force = force
        self.first_run: str | None = None  # the first stage this invocation runs (the ones before were done)
        self.state = load_state(self.source, self.out, force)
        self.results: dict[str, dict] = {name: s.get("result", {}) for name, s in self.state["stages"].items()}

    def _save_state(self) -> None:
        atomic_text(self.out / STATE, json.dumps(self.state | {"config": to_dict(self.config)}, indent=2))

    def done(self, stage: Stage) -> bool:
        entry = self.state["stages"].get(stage.name, {})
        return entry.get("status") == "done" and all(p.exists() for p in stage.outputs(self))

    def run(self) -> dict:
        make_folder(self.out, "chain")
        if self.force:
            for path in (p for stage in self.stages for p in stage.outputs(self)):
                if path.is_dir():
                    shutil.rmtree(path)
                else:
                    path.unlink(missing_ok=True)
        redo = False  # once a stage runs, every later one runs too: it depends on what changed
        for k, stage in enumerate(self.stages, 1):
            if self.done(stage) and not redo:
                self.log.stage(k, len(self.stages), stage.name, skipped=True)
                continue
            redo = True
            self.first_run = self.first_run or stage.name
            self.log.stage(k, len(self.stages), stage.name)
            start = time.perf_counter()
            try:
                result = stage.run(self)
            except (KeyboardInterrupt, Exception) as exc:  # one line for the user, the trace for whoever debugs it
                # train_run turns Ctrl-C into its own "resume with vitrina train" error: the chain's
                # advice is to rerun the chain
                if isinstance(exc, KeyboardInterrupt) or isinstance(exc.__context__, KeyboardInterrupt):
                    raise StageError(f"stage {stage.name} interrupted; run the same command again to continue "
                                     "(finished stages are kept, training resumes from its checkpoint)") from None
                self.log.trace(traceback.format_exc())
                what = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                if not isinstance(exc, VitrinaError):
                    what = f"{type(exc).__name__}: {what} (details in {self.out / LOG})"
                raise StageError(f"stage {stage.name} failed: {what}") from None
            seconds = round(time.perf_counter() - start, 1)
            self.results[stage.name] = result
            self.state["stages"][stage.name] = {"status": "done", "seconds": seconds, "result": jsonable(result)}
            self._save_state()
            self.log.finished(stage.name, seconds)
        return self.state


def load_state(source: Path, out: Path, force: bool) -> dict:
    """The recorded state of ``out`` (fresh with ``force``), refusing before any work a folder that cannot
    be written, holds another input's chain, or holds files and is not a vitrina chain folder (a user's
    folder is never written into, ``--force`` or not: it redoes only a chain's own stages)."""
    source, out = Path(source), Path(out)
    check_writable(out, "-o")
    if out.exists() and not out.is_dir():
        raise VitrinaError(f"-o {out} is a file; give a folder")
    path = out / STATE
    if path.exists():
        try:
            state = json.loads(path.read_text(encoding="utf-8"))
            assert isinstance(state, dict) and isinstance(state.get("stages"), dict)
        except (OSError, ValueError, AssertionError):
            if not force:
                raise VitrinaError(f"{path} is damaged; pass --force to start the chain again there") from None
            state = {}
        if not force:
            if state.get("input") != str(source.resolve()):
                raise VitrinaError(f"{out} holds the chain of {state.get('input')}; choose another -o, "
                                   "or pass --force to start again there")
            return state
    elif out.exists() and folder_kind(out) != "chain":
        others = [p.name for p in out.iterdir() if p.name != LOG and p.resolve() != source.resolve()]
        if others:
            raise VitrinaError(f"{out} exists and is not a vitrina run folder (it holds {', '.join(sorted(others)[:3])}"
                               f"{' ...' if len(others) > 3 else ''}); choose another -o")
    return {"input": str(source.resolve()), "stages": {}}


# ---- the stages ---------------------------------------------------------------------------------------
def _process(chain: Chain) -> dict:
    cfg = replace(chain.config.capture, overwrite=True)  # a rerun of this stage replaces its own scene
    report = process(chain.source, chain.scene, cfg, log=chain.log.message)
    return {"counts": report["counts"]}


def _train(chain: Chain) -> dict:
    from vitrina.train.run import train_run

    # resume only an interrupted training of this very scene: if process ran again, start afresh
    resume = chain.first_run == "train" and (chain.run_dir / "checkpoints" / "trainer.pt").exists()
    if resume:
        chain.log.message("resuming the interrupted training from its last checkpoint")
    # the chain bakes an asset, whose voxels are world-space boxes: a forward-facing capture is trained
    # in world space, not in NDC (TrainConfig.ndc)
    train = replace(chain.config.train, ndc=False)
    return train_run(chain.scene, chain.run_dir, train, holdout_views=f"::{chain.config.holdout_every}",
                     resume=resume, overwrite=not resume, log=chain.log.message)


def _bake_config(chain: Chain, name: str):
    return preset(name, **chain.config.bake_overrides)


def _bake(chain: Chain) -> dict:
    report = bake_run(chain.run_dir, chain.asset, _bake_config(chain, chain.config.preset), log=chain.log.message)
    return {"bytes": report["bytes"], "error_control": report["error_control"], "pruning": report["pruning"],
            "seconds": report["seconds"]}


def _preset_path(chain: Chain, name: str) -> Path:
    return chain.asset if name == chain.config.preset else chain.out / "presets" / f"{name}.vitrina"


def _presets(chain: Chain) -> dict:
    sizes = {}
    for name in chain.config.size_presets:
        path = _preset_path(chain, name)
        if name != chain.config.preset:
            chain.log.message(f"baking preset {name}")
            bake_run(chain.run_dir, path, _bake_config(chain, name), log=chain.log.message)
        sizes[name] = path.stat().st_size
    return {"bytes": sizes}


def _report(chain: Chain) -> dict:
    assets = {name: _preset_path(chain, name) for name in chain.config.size_presets}
    extra = {}
    if "compose" in chain.results and "composition" in chain.results["compose"]:
        extra["composition"] = chain.results["compose"] | {"moving_product": _moving_product(chain)}
    stages = {name: {k: v for k, v in s.items() if k != "result"} for name, s in chain.state["stages"].items()}
    chain.log.message("rendering held-out views and the turntable with the player")
    report = build_report(chain.out, chain.scene, chain.run_dir, chain.asset, assets, stages, chain.config.report,
                          chain.results.get("bake"), extra)
    held = report["held_out"]
    return {"field_psnr": held["field"]["psnr"] if held["field"] else None, "asset_psnr": held["asset"].get("psnr")}


def _moving_product(chain: Chain) -> dict:
    """The composition's asset at the clip's held-out times (the clip shows the demo's own scene: its
    frames, carried into the still scene's frame, are the composite's ground truth)."""
    from vitrina.compose.align import Similarity
    from vitrina.compose.synth import move_scene
    from vitrina.datasets import load
    from vitrina.report import REPORT_DIR, environment, moving_product_views

    chain.log.message("rendering the moving product at the clip's held-out times with the player")
    dynamic_config = json.loads((chain.out / "dynamic_run" / "config.json").read_text())
    similarity = Similarity.from_dict(chain.results["compose"]["similarity"])
    clip = move_scene(load(chain.out / "clip"), similarity)
    (chain.out / REPORT_DIR).mkdir(exist_ok=True)
    moving = moving_product_views(chain.out / "composition.vitrina", clip, dynamic_config["holdout_frames"],
                                  chain.out / REPORT_DIR, chain.config.report, environment(chain.run_dir))
    return moving | {"turntable": dynamic_config["resolved"].get("turntable", {}).get("value")}


STATIC_STAGES = [
    Stage("process", _process, lambda c: [c.scene / "transforms.json"]),
    Stage("train", _train, lambda c: [c.run_dir / "summary.json"]),
    Stage("bake", _bake, lambda c: [c.asset]),
    Stage("presets", _presets, lambda c: [_preset_path(c, n) for n in c.config.size_presets]),
]
REPORT_STAGE = Stage("report", _report, lambda c: [c.out / "report.json", c.out / "report.html"])


def run_chain(source: Path, out: Path, config: RunConfig = RunConfig(), force: bool = False, log=None,
              extra_stages: list[Stage] = ()) -> dict:
    """``vitrina run``: photos or a video at ``source`` -> asset + report in ``out``; returns the state."""
    source = Path(source)
    if not source.exists():
        raise VitrinaError(f"{source} does not exist: give a folder of 15-20 photos or a video")
    if config.preset not in PRESETS or not set(config.size_presets) <= set(PRESETS):
        raise VitrinaError(f"unknown preset; choose from: {', '.join(PRESETS)}")
    if config.preset not in config.size_presets:
        config = replace(config, size_presets=(*config.size_presets, config.preset))
    load_state(source, out, force)  # refuse a wrong output folder before anything is written into it
    with (log or Display(Path(out))) as display:
        chain = Chain(source, out, config, [*STATIC_STAGES, *extra_stages, REPORT_STAGE], force, display)
        return chain.run()


# ---- the demo ----------------------------------------------------------------------------------------
def _write_photos(images: np.ndarray, folder: Path) -> None:
    from PIL import Image

    tmp = folder.with_name(f".{folder.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for k, image in enumerate(images):
        Image.fromarray(np.round(np.clip(image, 0, 1) * 255).astype(np.uint8)).save(tmp / f"photo_{k:02d}.png")
    shutil.rmtree(folder, ignore_errors=True)
    os.replace(tmp, folder)


def _dynamic_stages(config: DemoConfig) -> list[Stage]:
    """The dynamic product clip: rendered, trained with a deformation field and composed into the
    static scene at the stand's four corner markers."""
    if not config.dynamic:
        return []

    def clip(chain: Chain) -> dict:
        from vitrina.datasets import write_scene
        from vitrina.synth import render_dynamic

        scene = render_dynamic(config.synth, config.clip_frames)
        write_scene(scene, chain.out / "clip", overwrite=True)
        return {"frames": config.clip_frames}

    def dynamic(chain: Chain) -> dict:
        from vitrina.train.dynamic import DynamicTrainConfig
        from vitrina.train.run import train_run

        # a product on a turntable; only the product is composed. Every 5th frame is held out, for the report
        cfg = DynamicTrainConfig(budget_minutes=config.dynamic_budget_minutes, max_steps=config.dynamic_max_steps,
                                 matte=True, motion="turntable")
        return train_run(chain.out / "clip", chain.out / "dynamic_run", cfg, holdout_views="::5", overwrite=True,
                         log=chain.log.message)

    def compose(chain: Chain) -> dict:
        from vitrina.compose.composition import compose_runs

        markers = _demo_markers(chain, config.synth)
        path = chain.out / "markers.json"
        path.write_text(json.dumps(markers))
        # the still scene's own watch goes where the turning one is placed: one product in the composition
        report = compose_runs(chain.run_dir, chain.out / "dynamic_run", path, chain.out / "composition",
                              overwrite=True, carve=True)
        from vitrina.bake.dynamic import bake_composition

        chain.log.message(f"baking the composition ({chain.config.preset})")
        baked = bake_composition(chain.out / "composition", chain.out / "composition.vitrina",
                                 _bake_config(chain, chain.config.preset), log=chain.log.message)
        return {"composition": str(chain.out / "composition"), "alignment": report["alignment"],
                "asset": str(chain.out / "composition.vitrina"), "bytes": baked["bytes"],
                "similarity": report["similarity"]}

    return [Stage("clip", clip, lambda c: [c.out / "clip" / "transforms.json"]),
            Stage("dynamic", dynamic, lambda c: [c.out / "dynamic_run" / "summary.json"]),
            Stage("compose", compose, lambda c: [c.out / "composition", c.out / "composition.vitrina"])]


def _demo_markers(chain: Chain, synth: SynthConfig) -> dict:
    """The stand's four top corners in both captures' frames. The clip is in the synthetic world's
    frame; the static scene in the SfM frame of ``process``, so the corners are carried there by the
    similarity that aligns the synthetic cameras with the SfM cameras (exact ground truth: the demo
    knows where it put the stand)."""
    from vitrina.sfm import pose_errors
    from vitrina.datasets import load
    from vitrina.synth import capture_cameras, stand_markers

    scene = load(chain.scene)
    truth, _ = capture_cameras(synth)
    order = [int(name.split("_")[1]) for name in scene.frame_names()]
    sim = pose_errors(scene.cameras.c2w, truth.c2w[order]).sim3  # SfM world -> synthetic world
    corners = stand_markers()
    inverse = np.linalg.inv(sim)
    static = corners @ inverse[:3, :3].T + inverse[:3, 3]
    return {"static": static.tolist(), "dynamic": corners.tolist()}


def demo(out: Path, config: DemoConfig = DemoConfig(), force: bool = False, log=None) -> dict:
    """``vitrina demo``: render the synthetic capture as photos in ``out/photos`` and run the chain."""
    from vitrina.synth import render_static

    out = Path(out)
    photos = out / "photos"
    load_state(photos, out, force)  # refuse a wrong output folder before anything is written into it
    if force or not photos.exists():
        out.mkdir(parents=True, exist_ok=True)
        _write_photos(render_static(config.synth).images, photos)
    stages = _dynamic_stages(config)
    with (log or Display(out)) as display:
        display.message(f"demo: {config.synth.n_views} photos of a synthetic {config.synth.product} in {photos}")
        return Chain(photos, out, config.run, [*STATIC_STAGES, *stages, REPORT_STAGE], force, display).run()


# ---- progress ---------------------------------------------------------------------------------------
class LoggedProgress:
    """A rich progress display (``columns`` before the elapsed time) whose every line is also appended,
    time-stamped, to ``out/log_name``: the chain's and the batch's displays."""

    log_name = LOG

    def __init__(self, out: Path, console=None, counted: bool = False):
        from rich.console import Console
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn,
                                   TimeElapsedColumn)

        self.out = Path(out)
        columns = [SpinnerColumn(), TextColumn("{task.description}", markup=False), BarColumn()]
        columns += [MofNCompleteColumn()] if counted else []
        self.progress = Progress(*columns, TimeElapsedColumn(), console=console or Console(stderr=True))
        self.file = None

    def __enter__(self):
        self.out.mkdir(parents=True, exist_ok=True)
        self.file = open(self.out / self.log_name, "a")
        self.progress.start()
        return self

    def __exit__(self, *exc) -> None:
        self.progress.stop()
        self.file.close()

    def _write(self, text: str) -> None:
        if self.file is not None:
            self.file.write(f"{time.strftime('%H:%M:%S')} {text}\n")
            self.file.flush()


class Display(LoggedProgress):
    """One rich progress display for the chain: a row per stage (its latest message, a bar while
    training), and every message also appended to ``OUT/pipeline.log``."""

    def __init__(self, out: Path, console=None):
        super().__init__(out, console)
        self.task = None
        self.name = ""

    def stage(self, k: int, n: int, name: str, skipped: bool = False) -> None:
        self.name = f"[{k}/{n}] {name}"
        if skipped:
            task = self.progress.add_task(f"{self.name}: done earlier, skipped", total=1)
            self.progress.update(task, completed=1)  # (sets the finish time, so the spinner stops)
            self._write(f"{name}: skipped (done earlier)")
            return
        self.task = self.progress.add_task(self.name, total=None)
        self._write(f"{name}: start")

    def message(self, record) -> None:
        """A stage's progress: a text line, or a training record (a dict with step, psnr, progress)."""
        if isinstance(record, dict):
            text = f"step {record['step']}, PSNR {record['psnr']:.2f} dB, {record['time']:.0f} s"
            if self.task is not None:
                self.progress.update(self.task, total=1.0, completed=min(float(record.get("progress", 0)), 1.0))
        else:
            text = str(record).strip()
        self._write(text)
        if self.task is not None:
            self.progress.update(self.task, description=f"{self.name}: {text[:90]}")

    def finished(self, name: str, seconds: float) -> None:
        self._write(f"{name}: done in {seconds:.1f} s")
        if self.task is not None:
            self.progress.update(self.task, description=f"{self.name}: done in {seconds:.0f} s", total=1, completed=1)
            self.task = None

    def trace(self, text: str) -> None:
        self._write(text)
