"""A training run on disk (DESIGN.md, Formats: ``run/``):

- ``config.json``: the data, the views and every training setting, so a run can be repeated;
- ``metrics.jsonl``: one JSON line per logged step (step, time, loss, PSNR, ...);
- ``checkpoints/field.pt`` (the field, its occupancy and environment map: what ``bake`` and ``eval``
  read) and ``checkpoints/trainer.pt`` (optimizer and schedule state, for ``--resume``);
- ``renders/<frame stem>.png`` and ``renders/metrics.json`` for the held-out views.
"""
from __future__ import annotations

import json
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from vitrina.datasets import Scene, load
from vitrina.errors import VitrinaError
from vitrina.evaluate import lpips_available, psnr, ssim
from vitrina.fields.background import EnvironmentMap
from vitrina.fields.grid import GridFieldConfig
from vitrina.priors import GeometryPriorConfig
from vitrina.render.views import render_image
from vitrina.outputs import atomic_file, atomic_text, check_folder, make_folder
from vitrina.train.checkpoint import load_checkpoint, load_field, save_checkpoint
from vitrina.train.trainer import TrainConfig, Trainer


def parse_views(spec: str | None, n: int) -> np.ndarray | None:
    """``"a:b:c"`` (a Python slice) or ``"3,7,12"`` -> indices into a list of ``n`` frames; None -> None."""
    if spec is None or spec == "":
        return None
    try:
        if ":" in spec:
            parts = [int(p) if p.strip() else None for p in spec.split(":")]
            if len(parts) > 3:
                raise ValueError
            picked = np.arange(n)[slice(*parts)]
        else:
            picked = np.array([int(p) for p in spec.split(",")])
    except ValueError:
        raise VitrinaError(f"bad view spec '{spec}': use a slice like 0:100:5 or a list like 0,5,10") from None
    if len(picked) == 0 or picked.min() < -n or picked.max() >= n:
        raise VitrinaError(f"view spec '{spec}' selects no frames or frames beyond the {n} of the train split")
    return np.unique(picked % n)


def config_from_dict(d: dict) -> TrainConfig:
    known = {f.name for f in fields(TrainConfig)}
    unknown = set(d) - known
    if unknown:
        raise VitrinaError(f"unknown training settings: {', '.join(sorted(unknown))}")
    d = dict(d)
    if "field" in d:
        d["field"] = GridFieldConfig(**d["field"])
    if "prior" in d:
        d["prior"] = GeometryPriorConfig(**d["prior"])
    for name in ("resolution_schedule", "ndc_resolution_schedule", "phases"):  # JSON lists back to the tuples of the defaults
        if name in d:
            d[name] = tuple(tuple(x) for x in d[name])
    if d.get("semantic_weights") is not None:
        d["semantic_weights"] = tuple(d["semantic_weights"])
    return TrainConfig(**d)


def choose_views(scene: Scene, train_views: str | None, holdout_views: str | None) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices (into the scene) to train on and to render at the end.

    Both specs index the train split. Without a holdout spec the scene's test split is held out
    (when it has one); held-out frames are never trained on.
    """
    train_split = scene.splits["train"]
    picked = parse_views(train_views, len(train_split))
    held = parse_views(holdout_views, len(train_split))
    train = train_split if picked is None else train_split[picked]
    if held is not None:
        holdout = train_split[held]
        train = np.setdiff1d(train, holdout)
    else:
        holdout = scene.splits.get("test", np.zeros(0, np.int64))
    if len(train) == 0:
        raise VitrinaError("no training views left after the holdout; choose fewer held-out views")
    return train, holdout


def read_run_config(run: Path) -> dict:
    """A run folder's ``config.json``, or one line saying why there is none to read."""
    try:
        saved = json.loads((Path(run) / "config.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise VitrinaError(f"{run} is not a run folder: no config.json (train one with vitrina train)") from None
    except (OSError, ValueError) as exc:
        raise VitrinaError(f"{run}/config.json cannot be read ({exc}); train the run again") from None
    if not isinstance(saved, dict) or not isinstance(saved.get("train"), dict) or "data" not in saved:
        raise VitrinaError(f"{run}/config.json is not a vitrina run's config; train the run again")
    return saved


def open_run(out: Path, data: Path, resume: bool, overwrite: bool, kind_flag: str = "") -> dict | None:
    """Check the run folder ``out`` before any work: for ``resume`` its saved config (returned), else that
    it can be written (``overwrite`` replaces only a run vitrina wrote). Nothing is deleted here."""
    out = Path(out)
    if resume:
        if not out.is_dir():
            raise VitrinaError(f"nothing to resume: {out} does not exist")
        saved = read_run_config(out)
        if not all((out / "checkpoints" / name).is_file() for name in ("field.pt", "trainer.pt")):
            raise VitrinaError(f"nothing to resume in {out}: it has no checkpoint (training stopped before its first "
                               f"one); start again with vitrina train {saved['data']}{kind_flag} -o {out} --overwrite")
        return saved
    check_folder(out, "run", overwrite, inputs=[data], also=f" (or continue it with vitrina train {data}{kind_flag} "
                                                              f"-o {out} --resume)")
    return None


def interrupted(step: int, saved_step: int | None, resume: str, restart: str) -> VitrinaError:
    """The one line for a Ctrl-C (or SIGTERM): what is on disk, and how to go on."""
    if saved_step is None:
        return VitrinaError(f"interrupted at step {step}, before any checkpoint was written; start again with "
                            f"{restart}")
    where = "saved" if saved_step == step else f"not saved (interrupted again while writing it); the one from step " \
                                                f"{saved_step} is kept"
    return VitrinaError(f"interrupted at step {step}; checkpoint {where}; continue with: {resume}")


def train_run(data: Path, out: Path, config: TrainConfig, train_views: str | None = None,
              holdout_views: str | None = None, resume: bool = False, overwrite: bool = False,
              checkpoint_every: int = 500, max_renders: int = 8, log=print) -> dict:
    """Train on the dataset at ``data`` into the run folder ``out``; returns the run summary."""
    out = Path(out)
    saved = open_run(out, data, resume, overwrite)
    if saved is not None:
        if saved.get("kind") == "dynamic":
            raise VitrinaError(f"{out} is a dynamic run; resume it with vitrina train --dynamic --resume")
        data, config = Path(saved["data"]), config_from_dict(saved["train"])
        train_views, holdout_views = saved.get("train_views_spec"), saved.get("holdout_views_spec")
    resume_cmd, restart_cmd = f"vitrina train {data} -o {out} --resume", f"vitrina train {data} -o {out} --overwrite"
    scene = load(data)
    train, holdout = choose_views(scene, train_views, holdout_views)
    if not resume:
        make_folder(out, "run", replace=True)  # the inputs are good: only now may an old run go
        (out / "checkpoints").mkdir()
        atomic_text(out / "config.json", json.dumps({
            "data": str(Path(data).resolve()), "format": scene.format, "train_views_spec": train_views,
            "holdout_views_spec": holdout_views, "train_frames": train.tolist(), "holdout_frames": holdout.tolist(),
            "train": asdict(config)}, indent=2))
    log(f"{scene.format} scene: {len(train)} training views, {len(holdout)} held out; "
        f"budget {config.budget_minutes:g} min / {config.max_steps} steps")
    trainer = Trainer(scene, config, train, log=lambda record: None)
    for note in trainer.notes:
        log(note)
    saved_step = None
    if resume:
        field, occupancy, _, state = load_checkpoint(out, restart_cmd)
        trainer.load_state(field, occupancy, state)
        saved_step = trainer.step
        log(f"resumed at step {trainer.step} ({trainer.elapsed:.0f} s trained)")

    def on_checkpoint(t: Trainer):
        nonlocal saved_step
        saved_step = save_run_checkpoint(out, t)

    with open(out / "metrics.jsonl", "a") as metrics:
        def on_log(record):
            metrics.write(json.dumps(record) + "\n")
            metrics.flush()
            log(record)

        try:
            trainer.fit(on_log=on_log, on_checkpoint=on_checkpoint, checkpoint_every=checkpoint_every)
        except KeyboardInterrupt:
            raise interrupted(trainer.step, saved_step, resume_cmd, restart_cmd) from None
    summary = {"steps": trainer.step, "seconds": round(trainer.elapsed, 1)}
    if len(holdout):
        summary |= evaluate_frames(trainer_renderer(trainer), scene, holdout[:max_renders], out / "renders")
    atomic_text(out / "summary.json", json.dumps(summary, indent=2))
    return summary


def save_run_checkpoint(out: Path, trainer: Trainer, extra: dict | None = None) -> int:
    """The trainer's checkpoint pair in the run folder ``out`` (``extra``: more metadata); its step."""
    envmap = None if trainer.envmap is None else trainer.envmap.logits.detach().clone()
    seen = None if trainer.envmap is None else trainer.envmap.mean_seen(trainer.rays.dirs)
    meta = {"step": trainer.step, "envmap": envmap, "background": trainer.background.clone(),
            "background_seen": seen, "step_ratio": trainer.step_ratio, "early_stop": trainer.config.early_stop}
    return save_checkpoint(out, trainer.field, trainer.occupancy, meta | (extra or {}), trainer.state_dict())


def trainer_renderer(trainer: Trainer):
    return lambda cameras, i: render_image(trainer.field, cameras, i, trainer.sample_step, trainer.occupancy,
                                           trainer.envmap if trainer.envmap is not None else trainer.background,
                                           trainer.config.early_stop)["rgb"]


def run_renderer(run: Path):
    """A function ``(cameras, i) -> rgb (H, W, 3)`` rendering the field saved in a run folder."""
    field, occupancy, extra = load_field(run)
    background = extra["background"]
    if extra.get("envmap") is not None:
        envmap = EnvironmentMap(extra["envmap"].shape[2])
        with torch.no_grad():
            envmap.logits.copy_(extra["envmap"])
        background = envmap
    step = field.voxel_size * extra.get("step_ratio", 0.5)
    return lambda cameras, i: render_image(field, cameras, i, step, occupancy, background,
                                           extra.get("early_stop", 1e-3))["rgb"]


def evaluate_frames(render, scene: Scene, frames, out_dir: Path) -> dict:
    """Render ``frames`` of ``scene`` to ``out_dir/<frame stem>.png`` and write ``metrics.json``
    (PSNR and SSIM per frame and their means; LPIPS marked unavailable when it cannot load)."""
    out_dir = make_folder(out_dir, "frames", replace=True)
    names = scene.frame_names()
    per_frame = {}
    for i in frames:
        i = int(i)
        image, reference = render(scene.cameras, i), scene.load_image(i)
        with atomic_file(out_dir / f"{names[i]}.png") as tmp:
            Image.fromarray(np.round(image * 255).astype(np.uint8)).save(tmp, format="PNG")
        per_frame[names[i]] = {"psnr": round(psnr(image, reference), 4), "ssim": round(ssim(image, reference), 5)}
    result = {
        "frames": per_frame,
        "psnr": round(float(np.mean([m["psnr"] for m in per_frame.values()])), 4) if per_frame else None,
        "ssim": round(float(np.mean([m["ssim"] for m in per_frame.values()])), 5) if per_frame else None,
        "lpips": "unavailable: the lpips package needs torchvision, which cannot be installed here"
        if not lpips_available() else "not computed",
    }
    atomic_text(out_dir / "metrics.json", json.dumps(result, indent=2))
    return {"psnr": result["psnr"], "ssim": result["ssim"]}


def eval_run(run: Path, data: Path | None, split: str, every: int, out: Path) -> dict:
    """``vitrina eval``: render every ``every``-th frame of ``split`` of ``data`` (default: the run's data)."""
    run = Path(run)
    if data is None:
        if not (run / "config.json").exists():
            raise VitrinaError(f"{run} has no config.json; pass --data")
        data = Path(json.loads((run / "config.json").read_text())["data"])
    scene = load(data)
    if split not in scene.splits:
        raise VitrinaError(f"no split '{split}' in {data}; it has: {', '.join(scene.splits)}")
    frames = scene.splits[split][::max(every, 1)]
    return evaluate_frames(run_renderer(run), scene, frames, out)
