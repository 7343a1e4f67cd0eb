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
    from vitrina.cli import _prior_switches

    from vitrina.train import SEMANTIC_WEIGHTS

    assert _prior_switches("all") == {"init_from_points": True, "geometry_prior": True, "depth_prior": True,
                                      "semantic_weights": SEMANTIC_WEIGHTS}
    assert _prior_switches("none") == {"init_from_points": False, "geometry_prior": False, "depth_prior": False,
                                       "semantic_weights": None}
    assert _prior_switches("init, semantic") == {"init_from_points": True, "geometry_prior": False,
                                                 "depth_prior": False, "semantic_weights": (0.1, 0.2, 0.7)}


def test_train_refuses_dynamic_only_flags_without_dynamic(tmp_path, capsys):
    from vitrina.cli import main

    code = main(["train", str(tmp_path), "-o", str(tmp_path / "run"), "--matte", "--no-time-loss"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and "--matte, --no-time-loss: only with --dynamic" in err and "\n" not in err
    assert not (tmp_path / "run").exists()
