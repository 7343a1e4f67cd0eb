"""A training run on disk (``docs/architecture.md``, "Run folders"), static or dynamic alike:

- ``config.json``: the data, the views, every training setting and the "auto" ones as resolved, so a
  run can be repeated; ``"kind": "dynamic"`` for a clip;
- ``metrics.jsonl``: one JSON line per logged step (step, time, loss, PSNR, ...);
- ``checkpoints/field.pt`` + ``checkpoints/trainer.pt``: the checkpoint pair (:mod:`.checkpoint`);
- ``renders/<frame stem>.png`` and ``renders/metrics.json`` for the held-out views; ``summary.json``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from vitrina import runs
from vitrina.configs import from_dict, to_dict
from vitrina.datasets import Scene, load
from vitrina.errors import VitrinaError
from vitrina.evaluate import lpips_available, psnr, ssim
from vitrina.outputs import atomic_file, atomic_text, check_folder, make_folder
from vitrina.checkpoint import load_checkpoint, save_checkpoint
from vitrina.train.clips import dynamic_labels, load_dynamic_scene, matte_scene
from vitrina.train.config import DynamicTrainConfig, TrainConfig
from vitrina.train.dynamic import DynamicTrainer
from vitrina.train.turntable import TurntableTrainer
from vitrina.train.trainer import Trainer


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


def config_from_dict(d: dict, dynamic: bool = False) -> TrainConfig:
    """The training settings of a run's ``config.json`` (``"train"``)."""
    return from_dict(DynamicTrainConfig if dynamic else TrainConfig, d, "config.json train")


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


def _load_scene(data: Path, config: TrainConfig, train_views, holdout_views):
    """``(scene, train frames, held-out frames, config)``: a clip resized and, with ``matte``, matted
    (the matte's color then fixed in the returned config)."""
    from dataclasses import replace

    if not isinstance(config, DynamicTrainConfig):
        scene = load(data)
        return (scene, *choose_views(scene, train_views, holdout_views), config)
    scene = load_dynamic_scene(data, config.image_scale)
    train, holdout = choose_views(scene, train_views, holdout_views)
    if config.motion == "turntable" and not config.matte:  # only the product turns (vitrina/train/turntable.py)
        config = replace(config, matte=True)
    if config.matte:
        scene = matte_scene(scene, dynamic_labels(scene, config.dynamic_labels), config.matte_color, data, train)
        config = replace(config, matte_color=tuple(float(c) for c in scene.background), background="constant")
    return scene, train, holdout, config


def train_run(data: Path, out: Path, config: TrainConfig, train_views: str | None = None,
              holdout_views: str | None = None, resume: bool = False, overwrite: bool = False,
              checkpoint_every: int = 500, max_renders: int = 8, log=print) -> dict:
    """Train on the dataset at ``data`` into the run folder ``out``; returns the run summary. A
    :class:`DynamicTrainConfig` trains a clip (``vitrina train --dynamic``)."""
    out, dynamic = Path(out), isinstance(config, DynamicTrainConfig)
    flag = " --dynamic" if dynamic else ""
    saved = open_run(out, data, resume, overwrite, kind_flag=flag)
    if saved is not None:
        if (saved.get("kind") == "dynamic") != dynamic:
            raise VitrinaError(f"{out} is a {'dynamic' if saved.get('kind') == 'dynamic' else 'static'} run; resume it "
                               f"{'with' if saved.get('kind') == 'dynamic' else 'without'} --dynamic")
        data, config = Path(saved["data"]), config_from_dict(saved["train"], dynamic)
        train_views, holdout_views = saved.get("train_views_spec"), saved.get("holdout_views_spec")
    resume_cmd = f"vitrina train {data}{flag} -o {out} --resume"
    restart_cmd = f"vitrina train {data}{flag} -o {out} --overwrite"
    scene, train, holdout, config = _load_scene(data, config, train_views, holdout_views)
    if dynamic and config.matte:
        log(f"matted onto {list(config.matte_color)}: the product alone, on a constant background")
    log(f"{scene.format} {'clip' if dynamic else 'scene'}: {len(train)} training {'frames' if dynamic else 'views'}, "
        f"{len(holdout)} held out; budget {config.budget_minutes:g} min / {config.max_steps} steps")
    trainer_class = (TurntableTrainer if config.motion == "turntable" else DynamicTrainer) if dynamic else Trainer
    trainer = trainer_class(scene, config, train, log=lambda record: None)
    for note in trainer.notes:
        log(note)
    if not resume:
        make_folder(out, "run", replace=True)  # every input read and checked: only now may an old run go
        (out / "checkpoints").mkdir()
        atomic_text(out / "config.json", json.dumps({
            **({"kind": "dynamic"} if dynamic else {}), "data": str(Path(data).resolve()), "format": scene.format,
            "train_views_spec": train_views, "holdout_views_spec": holdout_views, "train_frames": train.tolist(),
            "holdout_frames": holdout.tolist(), "train": to_dict(config), "resolved": trainer.resolved}, indent=2))
    saved_step = None
    if resume:
        field, occupancy, extra, state = load_checkpoint(out, restart_cmd)
        if dynamic and extra.get("dynamic") is None:
            raise VitrinaError(f"{out}'s checkpoint holds no deformation field; start again with {restart_cmd}")
        trainer.load_state(field.densified() if isinstance(trainer, DynamicTrainer) else field, occupancy, state, extra)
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
    if dynamic:
        summary["parameters"] = trainer.dynamic_field.parameter_count
    if len(holdout):
        summary |= evaluate_frames(lambda cameras, i: trainer.render_frame(int(i)), scene, holdout[:max_renders],
                                   out / "renders")
    atomic_text(out / "summary.json", json.dumps(summary, indent=2))
    return summary


def save_run_checkpoint(out: Path, trainer: Trainer) -> int:
    """The trainer's checkpoint pair in the run folder ``out``; its step."""
    envmap = None if trainer.envmap is None else trainer.envmap.logits.detach().clone()
    seen = None if trainer.envmap is None else trainer.envmap.mean_seen(trainer.rays.dirs)
    meta = {"step": trainer.step, "envmap": envmap, "background": trainer.background.clone(),
            "background_seen": seen, "step_ratio": trainer.step_ratio, "early_stop": trainer.config.early_stop}
    return save_checkpoint(out, trainer.field, trainer.model.saved_occupancy(), meta | trainer.model.checkpoint_extra(),
                           trainer.state_dict())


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
    """``vitrina eval`` of a run folder, static or dynamic: every ``every``-th frame of ``split`` of
    ``data`` (default: the run's data), a clip's frames each at its own time."""
    folder = runs.open(run)
    if isinstance(folder, runs.Composition):
        raise VitrinaError(f"{run} is a composition: evaluate it with vitrina eval (vitrina.compose.eval_composition)")
    data = Path(data) if data is not None else folder.data
    if isinstance(folder, runs.DynamicRun):
        train = folder.config["train"]
        scene = load_dynamic_scene(data, train.get("image_scale", 1.0),
                                   train.get("matte_color") if train.get("matte") else None, train.get("dynamic_labels"))
        render_at = folder.renderer()
        render = lambda cameras, i: render_at(cameras, i, float(scene.times[i]))  # noqa: E731
    else:
        scene = load(data)
        render = folder.renderer()
    if split not in scene.splits:
        raise VitrinaError(f"no split '{split}' in {data}; it has: {', '.join(scene.splits)}")
    return evaluate_frames(render, scene, scene.splits[split][::max(every, 1)], out)
