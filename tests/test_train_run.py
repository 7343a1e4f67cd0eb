"""The run folder: config, metrics, checkpoints, Ctrl-C safety, resume, eval contract."""
import json

import numpy as np
import pytest
from PIL import Image

from vitrina.cli import main
from vitrina.errors import VitrinaError
from vitrina.train import TrainConfig, Trainer
from vitrina.train.run import eval_run, parse_views, train_run

SMALL = dict(max_steps=60, budget_minutes=5, rays_per_step=1024, resolution_schedule=((0.0, 32), (0.5, 48)),
             log_every=10, occupancy_warmup=20, occupancy_every=20)


def test_parse_views():
    assert parse_views("0:100:5", 100).tolist() == list(range(0, 100, 5))
    assert parse_views("3,1,3", 10).tolist() == [1, 3]
    assert parse_views(None, 10) is None
    for bad in ("a:b", "1,x", "50", "1:2:3:4"):
        with pytest.raises(VitrinaError):
            parse_views(bad, 20)


def test_interrupt_saves_and_resume_finishes(data_dir, tmp_path, monkeypatch):
    data, run = data_dir / "dnerf_lego_tiny", tmp_path / "run"
    original = Trainer.train_step

    def interrupt_at_35(self, *args):
        if self.step == 35:
            raise KeyboardInterrupt
        return original(self, *args)

    monkeypatch.setattr(Trainer, "train_step", interrupt_at_35)
    with pytest.raises(VitrinaError, match="--resume"):
        train_run(data, run, TrainConfig(**SMALL), train_views="0:50:5", log=lambda *_: None)
    saved = json.loads((run / "config.json").read_text())
    assert saved["train_frames"] == list(range(0, 50, 5)) and saved["train"]["max_steps"] == 60
    torch = __import__("torch")
    assert torch.load(run / "checkpoints" / "trainer.pt", weights_only=False)["step"] == 35
    # grown at step 30 with occupancy known: the checkpoint (and so the resume) holds a sparse grid
    assert torch.load(run / "checkpoints" / "field.pt", weights_only=True)["index"] is not None
    monkeypatch.setattr(Trainer, "train_step", original)
    with pytest.raises(VitrinaError, match="exists"):
        train_run(data, run, TrainConfig(**SMALL), log=lambda *_: None)
    summary = train_run(data, run, TrainConfig(**SMALL), resume=True, log=lambda *_: None)
    assert summary["steps"] == 60
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == [10, 20, 30, 40, 50, 60]  # nothing lost, nothing repeated
    assert len(list((run / "renders").glob("*.png"))) == 8 and summary["psnr"] > 12


def test_cli_train_and_eval_contract(data_dir, tmp_path, capsys):
    run, out = tmp_path / "run", tmp_path / "eval"
    assert main(["train", str(data_dir / "dnerf_lego_tiny"), "-o", str(run), "--max-steps", "40",
                 "--train-views", "0:50:10"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["steps"] == 40
    result = eval_run(run, None, "test", 8, out)
    metrics = json.loads((out / "metrics.json").read_text())
    names = sorted(p.stem for p in out.glob("*.png"))
    assert names == sorted(metrics["frames"]) == ["frame_00061", "frame_00069", "frame_00077"]
    assert Image.open(out / "frame_00061.png").size == (100, 100)
    assert result["psnr"] == pytest.approx(np.mean([m["psnr"] for m in metrics["frames"].values()]), abs=1e-3)
    assert 0 < metrics["ssim"] < 1 and "unavailable" in metrics["lpips"]
    assert main(["eval", str(tmp_path / "nothing"), "--data", str(data_dir / "dnerf_lego_tiny"), "-o", str(out)]) == 1


def test_dynamic_run_interrupts_and_resumes(data_dir, tmp_path, monkeypatch):
    """A clip's run: Ctrl-C at step 25, the checkpoint pair of that step (with the deformation), --resume
    to the end with every logged step once; its config.json round-trips (the static and dynamic configs
    share one reader) and records the settings resolved at start."""
    from vitrina.train.dynamic import DynamicTrainConfig, DynamicTrainer

    data, run = data_dir / "dnerf_lego_tiny", tmp_path / "clip_run"
    config = DynamicTrainConfig(max_steps=40, budget_minutes=5, rays_per_step=512, log_every=10,
                                resolution_schedule=((0.0, 24), (0.5, 32)), occupancy_warmup=20, occupancy_every=20,
                                time_points=256)
    original = DynamicTrainer.train_step

    def interrupt_at_25(self, *args):
        if self.step == 25:
            raise KeyboardInterrupt
        return original(self, *args)

    monkeypatch.setattr(DynamicTrainer, "train_step", interrupt_at_25)
    with pytest.raises(VitrinaError, match="interrupted at step 25; checkpoint saved.*--dynamic.*--resume"):
        train_run(data, run, config, train_views="0:40:4", holdout_views="1,5", checkpoint_every=10,
                  log=lambda *_: None)
    monkeypatch.undo()
    saved = json.loads((run / "config.json").read_text())
    assert saved["kind"] == "dynamic" and saved["resolved"]["tv_color"] == {"value": 6e-3, "why": "configured"}
    torch = __import__("torch")
    field = torch.load(run / "checkpoints" / "field.pt", weights_only=False)
    assert field["extra"]["step"] == 25 and field["extra"]["dynamic"]["deformation"]
    with pytest.raises(VitrinaError, match="is a dynamic run; resume it with --dynamic"):
        train_run(data, run, TrainConfig(**SMALL), resume=True, log=lambda *_: None)
    summary = train_run(data, run, config, resume=True, log=lambda *_: None)
    assert summary["steps"] == 40 and summary["parameters"]["deformation"] > 10_000 and summary["psnr"] > 12
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == [10, 20, 30, 40]
    result = eval_run(run, None, "train", 8, tmp_path / "eval")  # a dynamic run's frames at their times
    assert result["psnr"] > 12
