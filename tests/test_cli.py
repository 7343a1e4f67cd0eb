import json
import subprocess
import sys

import pytest

from vitrina.cli import VERBS, main

DESIGN_VERBS = ["process", "segment", "train", "compose", "bake", "render", "view", "export", "publish", "eval",
                "run", "demo", "batch", "info"]


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "vitrina", *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def test_help_lists_every_verb_with_a_description():
    out = run_cli("--help")
    assert out.returncode == 0
    for verb in DESIGN_VERBS:
        line = next(line for line in out.stdout.splitlines() if line.strip().startswith(verb + " "))
        assert len(line.split()) >= 3, line  # the verb and a description
    assert list(VERBS) == DESIGN_VERBS


EXPECTED = {  # dataset -> (format, frames, splits, one intrinsic)
    "blender_lego_400": ("blender", 300, {"train": 100, "test": 200}, ("fx", 555.555516)),
    "dnerf_collision": ("dnerf", 150, {"train": 108, "val": 21, "test": 21}, ("cx", 400.0)),
    "dnerf_deformation": ("dnerf", 180, {"train": 126, "val": 27, "test": 27}, ("cy", 400.0)),
    "dnerf_lego_tiny": ("dnerf-npz", 81, {"train": 50, "val": 11, "test": 20}, ("fx", 138.888879)),
    "dtu_scan65_800": ("neus", 49, {"train": 49}, ("fx", 1446.1647)),
    "llff_fern": ("llff", 20, {"train": 17, "test": 3}, ("fx", 407.565792)),
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_info_json_on_every_shared_dataset(name, data_dir, capsys):
    assert main(["info", str(data_dir / name), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    fmt, frames, splits, (key, value) = EXPECTED[name]
    assert (result["format"], result["frames"], result["splits"]) == (fmt, frames, splits)
    got = result["intrinsics"][key]
    got = got["median"] if isinstance(got, dict) else got
    assert got == pytest.approx(value, abs=1e-3)
    assert result["masks"] == (name in ("dnerf_collision", "dnerf_deformation", "dtu_scan65_800"))
    assert result["depth"] == (name == "blender_lego_400")
    assert (result["time"] is not None) == name.startswith("dnerf")
    assert result["points"] == (10091 if name == "llff_fern" else 0)


def test_info_table_and_bad_path(data_dir, tmp_path):
    out = run_cli("info", data_dir / "dtu_scan65_800")
    assert out.returncode == 0 and "neus" in out.stdout and "800x600" in out.stdout
    bad = run_cli("info", tmp_path / "missing")
    assert bad.returncode == 1
    assert bad.stderr.strip().count("\n") == 0 and "does not exist" in bad.stderr
    assert "Traceback" not in bad.stderr


def test_prior_switches_map_to_the_training_config():
    from vitrina.train import SEMANTIC_WEIGHTS
    from vitrina.train.flags import FLAGS

    switches = next(row for row in FLAGS if row.name == "--priors").settings
    assert switches("all") == {"init_from_points": True, "geometry_prior": True, "depth_prior": True,
                               "semantic_weights": SEMANTIC_WEIGHTS}
    assert switches("none") == {"init_from_points": False, "geometry_prior": False, "depth_prior": False,
                                "semantic_weights": None}
    assert switches("init, semantic") == {"init_from_points": True, "geometry_prior": False, "depth_prior": False,
                                          "semantic_weights": (0.1, 0.2, 0.7)}


def test_train_refuses_dynamic_only_flags_without_dynamic(tmp_path, capsys):
    from vitrina.cli import main

    code = main(["train", str(tmp_path), "-o", str(tmp_path / "run"), "--matte", "--no-time-loss"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and "--matte, --no-time-loss: only with --dynamic" in err and "\n" not in err
    assert not (tmp_path / "run").exists()


# The training flags (vitrina/train/flags.py): each command line below gives the config it gave before the
# flags were generated from one table (recorded then: what differs from the class's defaults), or its error.
TRAIN_LINES = {
    "defaults": [],
    "budgets": ["--budget-minutes", "2.5", "--max-steps", "300"],
    "room": ["--box", "points", "--no-ndc", "--sh-degree", "1"],
    "priors none": ["--priors", "none"],
    "priors all": ["--priors", "all"],
    "priors spaced": ["--priors", "init, semantic"],
    "set after flags": ["--priors", "depth,poisson", "--sh-degree", "1", "--set", "lr=0.2",
                        "--set", "field.sh_degree=0"],
    "set text and lists": ["--set", "resolution_schedule=[[0,64],[0.5,128]]", "--set", "box=points"],
    "dynamic": ["--dynamic"],
    "dynamic shared flags": ["--dynamic", "--budget-minutes", "3", "--max-steps", "50", "--box", "points",
                             "--sh-degree", "1", "--matte", "--image-scale", "0.5"],
    "dynamic box": ["--dynamic", "--dynamic-box=-1,-1,-0.5,1,1,1.5"],
    "turntable": ["--dynamic", "--motion", "turntable"],
    "deform everywhere wins": ["--dynamic", "--dynamic-box=-1,-1,-1,1,1,1", "--deform-everywhere", "--no-time-loss"],
    "dynamic set last": ["--dynamic", "--deform-everywhere", "--set", "region=masks", "--set", "time_weight=0.1"],
    "dynamic keeps its priors and ndc": ["--dynamic", "--priors", "none", "--no-ndc"],
    "image scale 1 is no dynamic flag": ["--image-scale", "1.0"],
    "dynamic-only": ["--matte", "--no-time-loss"],
    "dynamic-only, all": ["--image-scale", "0.5", "--no-time-loss", "--deform-everywhere", "--dynamic-box",
                          "0,0,0,1,1,1", "--matte"],
    "bad priors": ["--priors", "init,foo"],
    "bad box": ["--dynamic", "--dynamic-box", "1,2,3"],
    "bad set": ["--set", "speed=2"],
    "bad set form": ["--set", "lr"],
}
TRAIN_CONFIGS = {
    "defaults": ["TrainConfig", {}],
    "budgets": ["TrainConfig", {"budget_minutes": 2.5, "max_steps": 300}],
    "room": ["TrainConfig", {"field.sh_degree": 1, "box": "points", "ndc": False}],
    "priors none": ["TrainConfig", {"init_from_points": False, "geometry_prior": False}],
    "priors all": ["TrainConfig", {"semantic_weights": [0.1, 0.2, 0.7], "depth_prior": True}],
    "priors spaced": ["TrainConfig", {"semantic_weights": [0.1, 0.2, 0.7], "geometry_prior": False}],
    "set after flags": ["TrainConfig", {"lr": 0.2, "init_from_points": False, "depth_prior": True}],
    "set text and lists": ["TrainConfig", {"resolution_schedule": [[0, 64], [0.5, 128]], "box": "points"}],
    "dynamic": ["DynamicTrainConfig", {}],
    "dynamic shared flags": ["DynamicTrainConfig", {"budget_minutes": 3.0, "max_steps": 50, "field.sh_degree": 1,
                                                    "box": "points", "image_scale": 0.5, "matte": True}],
    "dynamic box": ["DynamicTrainConfig", {"region": "box", "region_box": [[-1.0, -1.0, -0.5], [1.0, 1.0, 1.5]]}],
    "turntable": ["DynamicTrainConfig", {"motion": "turntable"}],
    "deform everywhere wins": ["DynamicTrainConfig", {"time_weight": 0.0, "region": "scene",
                                                      "region_box": [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]}],
    "dynamic set last": ["DynamicTrainConfig", {"time_weight": 0.1, "region": "masks"}],
    "dynamic keeps its priors and ndc": ["DynamicTrainConfig", {}],
    "image scale 1 is no dynamic flag": ["TrainConfig", {}],
    "dynamic-only": "vitrina train: error: --matte, --no-time-loss: only with --dynamic (a clip with per-frame times)",
    "dynamic-only, all": "vitrina train: error: --matte, --dynamic-box, --deform-everywhere, --no-time-loss, "
                         "--image-scale: only with --dynamic (a clip with per-frame times)",
    "bad priors": "vitrina train: error: --priors init,foo: unknown foo; use all, none or init,poisson,depth,semantic",
    "bad box": "vitrina train: error: --dynamic-box 1,2,3: expected six numbers x0,y0,z0,x1,y1,z1",
    "bad set": "vitrina train: error: --set speed=2: unknown setting 'speed'; see docs or the config's fields",
    "bad set form": "vitrina train: error: --set lr: expected NAME=VALUE, e.g. --set lr=0.2",
}
BENCH_LINES = {
    "off": ["--datasets", "lego", "--priors", "off"],
    "on": ["--datasets", "lego", "--priors", "on"],
    "semantic": ["--datasets", "dtu,synth", "--priors", "on", "--semantic-ablation"],
    "flags": ["--datasets", "synth,fern", "--priors", "both", "--sh-degree", "1", "--appearance-loss", "l1",
              "--alpha-weight", "0", "--distortion", "0.05", "--no-ndc", "--budget-minutes", "5", "--max-steps",
              "200", "--set", "lr=0.3", "--set", "field.sh_degree=0"],
}
_BENCH_FLAGS = {"budget_minutes": 5.0, "max_steps": 200, "ndc": False, "lr": 0.3, "appearance_loss": "l1",
                "alpha_weight": 0.0, "distortion": 0.05}
BENCH_CONFIGS = {
    "off": [["TrainConfig", {"field.sh_degree": 1, "init_from_points": False}]],
    "on": [["TrainConfig", {"field.sh_degree": 1, "points": "triangulate"}]],
    "semantic": [["TrainConfig", {"field.sh_degree": 1, "points": "triangulate"}],
                 ["TrainConfig", {"field.sh_degree": 1, "semantic_weights": [0.1, 0.2, 0.7], "points": "triangulate"}],
                 ["TrainConfig", {}], ["TrainConfig", {"semantic_weights": [0.1, 0.2, 0.7]}]],
    "flags": [["TrainConfig", _BENCH_FLAGS | {"init_from_points": False}], ["TrainConfig", _BENCH_FLAGS],
              ["TrainConfig", _BENCH_FLAGS | {"init_from_points": False}],
              ["TrainConfig", _BENCH_FLAGS | {"points": "triangulate"}]],
}


def _changes(config) -> tuple[str, dict]:
    """A config as its class and its settings that differ from the class's defaults (dotted names)."""
    from vitrina.configs import to_dict

    def flat(data, prefix=""):
        out = {}
        for key, value in data.items():
            out |= flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {prefix + key: value}
        return out

    got, default = flat(to_dict(config)), flat(to_dict(type(config)()))
    return type(config).__name__, {key: value for key, value in got.items() if value != default[key]}


def _train_outcome(monkeypatch, capsys, argv):
    seen = []
    monkeypatch.setattr("vitrina.train.run.train_run", lambda data, out, config, *a, **k: seen.append(config) or {})
    code = main(["train", "data", "-o", "run", *argv])
    err = capsys.readouterr().err.strip()
    return list(_changes(seen[0])) if code == 0 else err


@pytest.mark.parametrize("name", sorted(TRAIN_LINES))
def test_train_flags_give_the_configs_they_gave(name, monkeypatch, capsys):
    assert _train_outcome(monkeypatch, capsys, TRAIN_LINES[name]) == TRAIN_CONFIGS[name]


def test_run_budget_reaches_the_training_config(monkeypatch, capsys):
    seen = []
    monkeypatch.setattr("vitrina.pipeline.run_chain", lambda inp, out, config, force: seen.append(config) or {})
    monkeypatch.setattr("vitrina.cli._chain_summary", lambda *a: None)
    assert main(["run", "photos", "-o", "out", "--budget-minutes", "3.5"]) == 0
    assert list(_changes(seen[0].train)) == ["TrainConfig", {"budget_minutes": 3.5}]


def _bench_configs(monkeypatch, tmp_path, argv) -> list:
    """The training configs bench/static.py builds for ``argv``, each row's, without data or training."""
    import importlib.util
    from pathlib import Path
    from types import SimpleNamespace

    spec = importlib.util.spec_from_file_location("bench_static", Path(__file__).parents[1] / "bench" / "static.py")
    static = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(static)
    seen = []

    class Trainer:
        def __init__(self, scene, config, train, log):
            seen.append(config)
            self.config, self.notes, self.distortion, self.ndc, self.initial_loss = config, [], 0.0, None, 0.0

        def fit(self, on_log):
            return {"seconds": 0.0, "steps": 0, "converged_at": None}

    for name in static.PROTOCOLS:
        monkeypatch.setitem(static.PROTOCOLS, name, lambda: (SimpleNamespace(points=None), [0], [0], False))
    monkeypatch.setattr(static, "Trainer", Trainer)
    monkeypatch.setattr(static, "score", lambda *a: (0.0, 0.0))
    monkeypatch.setattr(static, "RESULTS", tmp_path)
    monkeypatch.setattr(sys, "argv", ["static.py", *argv])
    static.main()
    return [list(_changes(config)) for config in seen]


@pytest.mark.parametrize("name", sorted(BENCH_LINES))
def test_bench_static_flags_give_the_configs_they_gave(name, monkeypatch, tmp_path, capsys):
    assert _bench_configs(monkeypatch, tmp_path, BENCH_LINES[name]) == BENCH_CONFIGS[name]


def test_every_training_flag_sets_config_fields_and_defaults_to_theirs():
    import dataclasses

    from vitrina.cli import build_parser
    from vitrina.train.flags import FLAGS, setting

    args = build_parser().parse_args(["train", "data", "-o", "run"])
    for row in FLAGS:
        config = row.config()
        for name in row.fields:
            group = config
            for part in name.split("."):
                assert part in {f.name for f in dataclasses.fields(group)}, (row.name, name)
                group = getattr(group, part)
        value = getattr(args, row.dest)
        assert value == row.default_value(), row.name
        if not row.switch and value is not None:  # the default value gives the config's own settings
            assert row.settings(value) == {name: setting(config, name) for name in row.fields}, row.name
    assert [r.name for r in FLAGS if r.only == "dynamic"] == [  # the order of the refusal without --dynamic
        "--matte", "--dynamic-box", "--deform-everywhere", "--motion", "--no-time-loss", "--image-scale"]


def test_train_help_lists_every_training_flag_with_the_configs_defaults(capsys):
    from vitrina.train.flags import FLAGS

    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    for flag in [row.name for row in FLAGS] + ["--dynamic", "--set"]:
        assert f" {flag} " in out, flag
    for text in ("wall-clock training budget (default 10)", "step budget (default 100000)", "--box {scene,points}",
                 "--sh-degree {0,1}", "(default: init,poisson)", "--dynamic: resize images on load, e.g. 0.5 for "
                 "D-NeRF's 800 px (default 1)", "--dynamic-box x0,y0,z0,x1,y1,z1"):
        assert text in out, text


def test_verbs_other_than_train_and_run_start_without_torch(tmp_path):
    code = ("import sys; from vitrina.cli import main; main(['info', sys.argv[1]]); "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "missing")], capture_output=True, text=True,
                         timeout=120)
    assert out.stdout.strip() == "False", out.stderr
