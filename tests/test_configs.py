"""vitrina.configs: every config class survives to_dict -> JSON -> from_dict unchanged, bad values are one
line, and a misspelt choice is refused where the config is built."""
import dataclasses
import json

import pytest

from vitrina.bake.config import BakeConfig, LodConfig
from vitrina.batch import BatchConfig
from vitrina.capture.pipeline import CaptureConfig
from vitrina.configs import from_dict, to_dict
from vitrina.errors import VitrinaError
from vitrina.report import ReportConfig
from vitrina.export.export import ExportConfig
from vitrina.fields.deformation import DeformationFieldConfig
from vitrina.fields.grid import GridFieldConfig
from vitrina.pipeline import DemoConfig, RunConfig, tiny_demo_config
from vitrina.player.scene import RenderConfig
from vitrina.priors.geometry import GeometryPriorConfig
from vitrina.segment.geometry import GeometryConfig
from vitrina.segment.pipeline import SegmentConfig
from vitrina.synth.render import SynthConfig
from vitrina.train.config import SEMANTIC_WEIGHTS, DynamicTrainConfig, TrainConfig
from vitrina.viewer.server import ViewerConfig

CONFIGS = [TrainConfig, DynamicTrainConfig, GridFieldConfig, DeformationFieldConfig, GeometryPriorConfig, BakeConfig,
           LodConfig, CaptureConfig, SegmentConfig, GeometryConfig, ReportConfig, ExportConfig, RenderConfig,
           ViewerConfig, SynthConfig, RunConfig, DemoConfig, BatchConfig]


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_round_trip(cls):
    config = cls()
    assert from_dict(cls, json.loads(json.dumps(to_dict(config)))) == config


def test_round_trip_of_non_defaults():
    configs = [TrainConfig(semantic_weights=SEMANTIC_WEIGHTS, box="points", field=GridFieldConfig(sh_degree=1),
                           resolution_schedule=((0.0, 32), (0.5, 48)), color_lr=0.01),
               DynamicTrainConfig(region="box", region_box=((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)), matte=True,
                                  matte_color=(1.0, 0.0, 1.0), dynamic_labels=(2,)),
               tiny_demo_config()]
    for config in configs:
        assert from_dict(type(config), json.loads(json.dumps(to_dict(config)))) == config


def test_bad_values_are_one_line():
    for data, match in (({"lr": "fast"}, "lr is 'fast', not a number"), ({"box": "room"}, "box is 'room'; choose"),
                        ({"speed": 2}, "unknown TrainConfig settings: speed"),
                        ({"field": {"sh_degree": 1.5}}, "field.sh_degree is 1.5, not a whole number"),
                        ({"phases": 3}, "phases is 3, not a list"), ({"ndc": 1}, "not true or false")):
        with pytest.raises(VitrinaError, match=match):
            from_dict(TrainConfig, data)
    with pytest.raises(VitrinaError, match="appearance_loss 'l2': choose one of"):
        TrainConfig(appearance_loss="l2")  # was silently L1


def test_every_config_class_is_tested():
    """A new config class joins CONFIGS (its round trip is the contract of config.json and resume)."""
    import importlib
    import pkgutil

    import vitrina

    found = set()
    for module in pkgutil.walk_packages(vitrina.__path__, "vitrina."):
        if module.name == "vitrina.__main__":
            continue
        for value in vars(importlib.import_module(module.name)).values():
            if dataclasses.is_dataclass(value) and isinstance(value, type) and value.__name__.endswith("Config") \
                    and value.__module__ == module.name:
                found.add(value)
    assert found <= set(CONFIGS), sorted(c.__name__ for c in found - set(CONFIGS))


def test_settings_named_as_older_releases_still_read(tmp_path):
    """Before the spelling became "color", config.json and the field checkpoint said "colour"
    (``color_lr`` was ``colour_lr``, ``matte_color`` ``matte_colour``): such runs still read, as they were."""
    import torch

    from vitrina.checkpoint import load_field, save_field
    from vitrina.fields.grid import GridField

    old = {"colour_lr": 0.01, "tv_colour": 0.002, "field": {"sh_degree": 1}}
    assert from_dict(TrainConfig, old) == TrainConfig(color_lr=0.01, tv_color=0.002, field=GridFieldConfig(sh_degree=1))
    assert from_dict(DynamicTrainConfig, {"matte_colour": [1.0, 0.0, 1.0]}).matte_color == (1.0, 0.0, 1.0)
    field = GridField(GridFieldConfig(), torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]), 8)
    with torch.no_grad():
        field.color.uniform_(-2.0, 2.0)
    path = save_field(tmp_path / "field.pt", field)
    state = torch.load(path, weights_only=True)
    state["colour"] = state.pop("color")  # as an older release wrote it
    torch.save(state, path)
    loaded, _, _ = load_field(path)
    assert torch.equal(loaded.color, field.color)
