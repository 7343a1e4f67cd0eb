"""The curated training flags of ``vitrina train`` (also of ``vitrina run`` and bench/static.py), as one table.

A row is a flag, the config fields it sets (dotted into a nested config: ``field.sh_degree``), how its
value becomes their settings, whether only a clip (``--dynamic``) takes it, and its help. Defaults and
choices are the config dataclass's own (the field's default, its ``Literal`` choices), never retyped.
:func:`add_flags` makes a parser's arguments from the table and :func:`training_config` the config from the
parsed arguments, ``--set NAME=VALUE`` (:func:`vitrina.configs.override`) last.
"""
from __future__ import annotations

import argparse
import dataclasses
import typing
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Literal

from vitrina.configs import override
from vitrina.errors import VitrinaError
from vitrina.train.config import SEMANTIC_WEIGHTS, DynamicTrainConfig, TrainConfig

PRIORS = {"init": "init_from_points", "poisson": "geometry_prior", "depth": "depth_prior",
          "semantic": "semantic_weights"}  # --priors name -> the switch it turns on


def prior_switches(spec: str) -> tuple:
    """``--priors`` -> the settings of :data:`PRIORS`' switches (the priors ablation's)."""
    chosen = set(PRIORS) if spec == "all" else set() if spec == "none" else {p.strip() for p in spec.split(",")}
    unknown = chosen - set(PRIORS)
    if unknown:
        raise VitrinaError(f"--priors {spec}: unknown {', '.join(sorted(unknown))}; "
                           f"use all, none or {','.join(PRIORS)}")
    return tuple((SEMANTIC_WEIGHTS if name in chosen else None) if name == "semantic" else name in chosen
                 for name in PRIORS)


def parse_box(text: str) -> tuple:
    """``--dynamic-box x0,y0,z0,x1,y1,z1`` -> its two corners."""
    try:
        values = [float(v) for v in text.split(",")]
        assert len(values) == 6
    except (ValueError, AssertionError):
        raise VitrinaError(f"--dynamic-box {text}: expected six numbers x0,y0,z0,x1,y1,z1") from None
    return (tuple(values[:3]), tuple(values[3:]))


@dataclass(frozen=True)
class Flag:
    name: str
    fields: tuple[str, ...]  # the config fields it sets
    help: str  # "{default}": the default as one would type it; a clip's flag gets "--dynamic: " before it
    # the settings of `fields`: a tuple makes a bare flag that sets them when given, a function maps the
    # given value to them, None: the value is the one field's setting (its type and choices the field's)
    to: Callable[[Any], tuple] | tuple | None = None
    only: Literal["static", "dynamic"] | None = None  # dynamic: refused without --dynamic; static: a clip keeps its own
    default: Callable[[TrainConfig], Any] | None = None  # for a mapped value: the one that gives the config's own
    choices: tuple | None = None  # for a field without Literal choices
    metavar: str | None = None

    @property
    def dest(self) -> str:
        return self.name.removeprefix("--").replace("-", "_")

    @property
    def switch(self) -> bool:
        return isinstance(self.to, tuple)

    def config(self) -> TrainConfig:
        """The default config of the kind that has this flag's fields."""
        return DynamicTrainConfig() if self.only == "dynamic" else TrainConfig()

    def default_value(self):
        """What the parser holds when the flag is not given: off, the config's own setting, or None (nothing)."""
        if self.switch:
            return False
        if self.default is not None:
            return self.default(self.config())
        return setting(self.config(), self.fields[0]) if self.to is None else None

    def settings(self, value) -> dict:
        values = self.to if self.switch else self.to(value) if self.to else (value,)
        return dict(zip(self.fields, values, strict=True))

    def given(self, value) -> bool:
        return value is True if self.switch else value is not None and value != self.default_value()

    def argument(self) -> dict:
        """``add_argument``'s keywords."""
        text = ("--dynamic: " if self.only == "dynamic" else "") + self.help
        if self.switch:
            return {"action": "store_true", "help": text}
        default = self.default_value()
        shown = f"{default:g}" if isinstance(default, float) else str(default)
        kwargs = {"default": default, "help": text.format(default=shown), "metavar": self.metavar}
        if self.to is None:
            hint = field_type(type(self.config()), self.fields[0])
            literal = typing.get_args(hint) if typing.get_origin(hint) is Literal else None
            kwargs |= {"type": type(literal[0]) if literal else hint, "choices": self.choices or literal}
        return kwargs


FLAGS = (
    Flag("--budget-minutes", ("budget_minutes",), "wall-clock training budget (default {default})"),
    Flag("--max-steps", ("max_steps",), "step budget (default {default})"),
    Flag("--box", ("box",), "the field's box: the scene box (default), or around the sparse points, for a room "
                            "whose walls and floor belong to the scene (e.g. the static side of vitrina compose)"),
    Flag("--no-ndc", ("ndc",), "a forward-facing capture's field in world space instead of normalised device "
                               "coordinates (slower and less sharp, but bake, export and compose need it; see README)",
         to=(False,)),
    Flag("--sh-degree", ("field.sh_degree",),
         "1: view-dependent color (degree-1 spherical harmonics; ~1.8x a step). It pays on glossy products (DTU's "
         "skull: +2 dB) and loses elsewhere; the asset keeps it (see README)", choices=(0, 1)),
    Flag("--priors", tuple(PRIORS.values()),
         "priors to use: a comma list of init (start from the points), poisson (densify them), depth (L_geo; needs "
         "poisson; off by default, see README), semantic (class weights in L_app); or all, or none "
         "(default: {default})", to=prior_switches, only="static", metavar="LIST",
         default=lambda config: ",".join(name for name, switch in PRIORS.items() if getattr(config, switch))),
    # a clip's (the order of the one-line refusal without --dynamic)
    Flag("--matte", ("matte",), "train on the product alone (the rest of each frame, by its label maps, becomes one "
                                "constant color): for a product that vitrina compose places in another scene",
         to=(True,), only="dynamic"),
    Flag("--dynamic-box", ("region", "region_box"),
         "the box the product moves in, scene units (default: from the label maps)",
         to=lambda text: ("box", parse_box(text)), only="dynamic", metavar="x0,y0,z0,x1,y1,z1"),
    Flag("--deform-everywhere", ("region",), "deformation over the whole scene box (the ablation of the local region)",
         to=("scene",), only="dynamic"),  # after --dynamic-box: it wins
    Flag("--motion", ("motion",), "free: the deformation field alone (default {default}); turntable: the product "
                                  "turns about one axis (estimated from the label maps) plus the deformation as a "
                                  "residual", only="dynamic"),
    Flag("--no-time-loss", ("time_weight",), "without L_time (ablation)", to=(0.0,), only="dynamic"),
    Flag("--image-scale", ("image_scale",), "resize images on load, e.g. 0.5 for D-NeRF's 800 px (default {default})",
         only="dynamic"),
)
DYNAMIC_HELP = "a clip with per-frame time: canonical grid + deformation field in the dynamic region"
SET_HELP = ("any other training setting (vitrina/train/config.py), e.g. --set lr=0.2 --set field.sh_degree=1 "
            "--set resolution_schedule=[[0,64],[0.5,128]]; repeatable")


def setting(config, name: str):
    """A config's setting by its dotted name."""
    for part in name.split("."):
        config = getattr(config, part)
    return config


def field_type(cls: type, name: str):
    """The type hint of a config class's setting by its dotted name."""
    *groups, last = name.split(".")
    for part in groups:
        cls = typing.get_type_hints(cls)[part]
    return typing.get_type_hints(cls)[last]


def _replaced(config, name: str, value):
    group, _, rest = name.partition(".")
    return dataclasses.replace(config, **{group: _replaced(getattr(config, group), rest, value) if rest else value})


def add_flags(parser: argparse.ArgumentParser, names: Iterable[str] | None = None,
              overrides: bool = True) -> dict[str, argparse.Action]:
    """The rows ``names`` (default: all) as ``parser``'s arguments in the table's order, ``--dynamic`` before
    the first of a clip's, then ``--set`` (``overrides``); returns each flag's action (for a caller's own default)."""
    names = None if names is None else set(names)
    rows = [row for row in FLAGS if names is None or row.name in names]
    assert names is None or len(rows) == len(names), f"not training flags: {names - {row.name for row in rows}}"
    actions = {}
    for row in rows:
        if row.only == "dynamic" and "--dynamic" not in actions:
            actions["--dynamic"] = parser.add_argument("--dynamic", action="store_true", help=DYNAMIC_HELP)
        actions[row.name] = parser.add_argument(row.name, **row.argument())
    if overrides:
        actions["--set"] = parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                                               help=SET_HELP)
    parser.set_defaults(training_flags=tuple(row.name for row in rows))
    return actions


def training_config(args: argparse.Namespace, base: dict | None = None) -> TrainConfig:
    """The config that arguments parsed by :func:`add_flags`'s ask for: :class:`DynamicTrainConfig` with
    ``--dynamic``, else :class:`TrainConfig`, with ``base`` (dotted names: a caller's own defaults), then each
    flag's settings (a value flag's unless None, a bare one's when given), then ``--set``."""
    dynamic = getattr(args, "dynamic", False)
    rows = [row for row in FLAGS if row.name in args.training_flags]
    clip_only = [row.name for row in rows if row.only == "dynamic" and row.given(getattr(args, row.dest))]
    if clip_only and not dynamic:
        raise VitrinaError(f"{', '.join(clip_only)}: only with --dynamic (a clip with per-frame times)")
    settings = dict(base or {})
    for row in rows:
        value = getattr(args, row.dest)
        if row.only != ("static" if dynamic else "dynamic") and (value is True if row.switch else value is not None):
            settings |= row.settings(value)
    config = DynamicTrainConfig() if dynamic else TrainConfig()
    for name, value in settings.items():
        config = _replaced(config, name, value)
    return override(config, getattr(args, "set", []))
