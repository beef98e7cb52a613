"""Registries by name: the experiments (``reproduce NAME``) and the built-in controllers.

The walkers' registry is :mod:`manifold_control.walkers`. The command line reads its
choices from these tables, so a new walker, controller or experiment is one entry here.

* An **experiment** is a module whose ``EXPERIMENT`` is its spec, a subclass of
  :class:`~manifold_control.experiments.engine.Experiment`: ``start(out, config, *,
  progress, workers)`` runs it, ``config_class`` is its configuration (a frozen dataclass
  with a ``quick()`` variant), ``configure(config, **options)`` applies the command
  line's experiment options (those not in its ``options`` are refused) and
  ``trial_terrains(config)`` gives the terrains the RL baseline walks too.
* A **built-in controller** is a name (``passive``, ``hzd``) with a loader per walker that
  returns ``(walker, policy, params, start state)``, and the incline it was made for.
* A **gait** is a walker's HZD gait design: a module whose ``SPEC`` is its
  :class:`~manifold_control.control.gait_design.GaitSpec` (the ``gait`` command; the
  walker's shipped gait file is its result, and the ``hzd`` built-in walks it).
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from manifold_control import simulate, walkers
from manifold_control.errors import InputError

EXPERIMENTS: dict[str, str] = {
    "compass": "manifold_control.experiments.compass",
    "rabbit": "manifold_control.experiments.rabbit",
    "threelink": "manifold_control.experiments.threelink",
}


def experiment_names() -> tuple[str, ...]:
    return tuple(EXPERIMENTS)


#: ``reproduce`` options that belong to some experiments only (their ``configure``), and
#: ``protocol`` (``paper``: the configuration's ``paper()``, where the paper has the
#: experiment)
EXPERIMENT_OPTIONS = ("batch", "eta_fraction", "u_max", "effort_form", "anchor",
                      "validation_walks", "protocol")
PROTOCOLS = ("default", "paper")


def experiment(name: str) -> ModuleType:
    """The experiment module registered as ``name``."""
    if name not in EXPERIMENTS:
        raise InputError(f"unknown experiment {name!r} (choose from {', '.join(EXPERIMENTS)})")
    return importlib.import_module(EXPERIMENTS[name])


def build_config(name: str, *, quick: bool = False, seed: int = 0,
                 options: dict | None = None) -> Any:
    """The configuration of experiment ``name``: its default (or ``quick()``) one with
    ``seed`` and the experiment ``options`` (keys of :data:`EXPERIMENT_OPTIONS`; one that
    does not apply to this experiment raises :class:`InputError`). ``protocol="paper"``
    starts from the configuration's ``paper()`` instead of its defaults."""
    spec = experiment(name).EXPERIMENT
    given = {k: v for k, v in (options or {}).items() if v}
    protocol = given.pop("protocol", "default")
    if protocol not in PROTOCOLS:
        raise InputError(f"unknown protocol {protocol!r} (choose from {', '.join(PROTOCOLS)})")
    if protocol == "paper":
        if not hasattr(spec.config_class, "paper"):
            raise InputError(f"reproduce {name} has no paper protocol: the paper has no "
                             f"{name} experiment")
        if quick:
            raise InputError("--protocol paper is the paper's full run; it does not combine "
                             "with --quick")
        if given:
            raise InputError(f"--protocol paper keeps the paper's settings; it does not "
                             f"combine with --{next(iter(given)).replace('_', '-')}")
        base = spec.config_class.paper()
    else:
        base = spec.config_class.quick() if quick else spec.config_class()
    config = dataclasses.replace(base, seed=seed)
    for key in given:
        if key not in EXPERIMENT_OPTIONS or key not in spec.options:
            raise InputError(f"--{key.replace('_', '-')} does not apply to reproduce {name}")
    return spec.configure(config, **given)


GAITS: dict[str, str] = {
    "rabbit": "manifold_control.experiments.rabbit_gait",
    "threelink": "manifold_control.experiments.threelink_gait",
}


def gait_spec(model: str) -> Any:
    """The :class:`~manifold_control.control.gait_design.GaitSpec` of walker ``model``."""
    if model not in GAITS:
        raise InputError(f"no gait design for {model!r} (choose from {', '.join(GAITS)})")
    return importlib.import_module(GAITS[model]).SPEC


def _passive(model: str):
    walker = walkers.get(model)
    return walker, simulate.ZeroPolicy(walker.n_control), None, walker.default_state()


def _hzd(model: str):
    from manifold_control.control import hzd

    return hzd.default_controller(walkers.get(model))


@dataclass(frozen=True)
class Builtin:
    """A built-in controller: its loader per walker and the incline it was made for."""

    description: str
    loaders: dict  #: walker name -> loader(walker name) -> (walker, policy, params, x0)
    inclines: dict  #: walker name -> incline (rad)
    default_model: str


BUILTINS: dict[str, Builtin] = {
    "passive": Builtin("the zero policy: the passive walker",
                       {name: _passive for name in walkers.names()},
                       {"compass": -0.05}, "compass"),
    "hzd": Builtin("the hybrid-zero-dynamics controller of the shipped gait",
                   dict.fromkeys(GAITS, _hzd), dict.fromkeys(GAITS, 0.0), "rabbit"),
}


def builtin_names() -> tuple[str, ...]:
    return tuple(BUILTINS)


def _model(name: str, model: str | None) -> str:
    b = BUILTINS[name]
    model = b.default_model if model is None else model
    if model not in b.loaders:
        raise InputError(f"{name} is a {' or '.join(b.loaders)} controller, not {model}")
    return model


def load_builtin(name: str, model: str | None = None):
    """``(walker, policy, params, start state)`` of a built-in controller on ``model``
    (default: the controller's own walker)."""
    model = _model(name, model)
    return BUILTINS[name].loaders[model](model)


def builtin_incline(name: str, model: str | None = None) -> float:
    """The incline a built-in controller was made for (0 where none is stated)."""
    model = _model(name, model)
    return BUILTINS[name].inclines.get(model, 0.0)
