"""Manifold control of the three-link biped with a torso: ``reproduce threelink``.

The RABBIT protocol (:mod:`manifold_control.experiments.hzd_shaping`) on a third walker
(:mod:`manifold_control.walkers.threelink`), shaped both ways:

1. The initial ring fitted to the HZD controller of the shipped three-link gait
   (:mod:`manifold_control.experiments.threelink_gait`) on flat ground.
2. Shaping by the pathwise gradient (eqs. 6-7) of eq. 8's value, uphill and downhill
   from the initial ring (two branches), then relocation.
3. Margins, Floquet multipliers and J of HZD and every ring.
4. The composite: up to three rings chosen greedily on 30 validation terrains (with
   ``composite_choice="cover"``: the rings whose margins together cover most of the trial
   terrains' incline range).
5. The composite, HZD and every ring walk 30 seeded rough terrains
   (0 -> ``high`` -> ``low`` -> 0 in tiles ``step`` apart).

Every number is a :class:`ThreeLinkConfig` default; why, and what was measured, is in
the documentation (``docs/threelink.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

from manifold_control.control import ring as ring_mod
from manifold_control.experiments import engine, hzd_shaping


@dataclass(frozen=True)
class ThreeLinkTrialConfig(hzd_shaping.HzdTrials):
    """Rough terrains 0 -> high -> low -> 0 within the HZD controller's reach and beyond."""

    first_seed: int = 4000
    low: float = -0.06
    high: float = 0.06
    step: float = 0.02
    validation_first_seed: int = 5000


@dataclass(frozen=True)
class ThreeLinkConfig(hzd_shaping.HzdConfig):
    """Every parameter of the three-link experiment (the RABBIT protocol's fields)."""

    ring: ring_mod.RingOptions = ring_mod.RingOptions(
        n_pe=120, dt=2e-3, settle_strides=8, settle_tol=1e-6, width=0.01, samples_per_pe=4,
        fit="taylor", mean_spacing=0.03)
    incline_step: float = 0.01  #: uphill, per iteration
    iterations: int = 8  #: uphill
    down_step: float = -0.01
    down_iterations: int = 8
    horizon: float = 2.0
    gradient_method: str = "forward"  #: compiles faster than reverse mode at 120 PEs
    u_max: float = 50.0  #: eq. 8's torque scale: the actuators' bound
    margin_span: tuple[float, float] = (-0.3, 0.3)
    margin_step: float = 0.02
    composite_rings: int = 3
    trials: ThreeLinkTrialConfig = ThreeLinkTrialConfig()

    @staticmethod
    def quick() -> ThreeLinkConfig:
        """A small run for tests and demos: one iteration each way, 30 PEs."""
        return ThreeLinkConfig(
            ring=ring_mod.RingOptions(n_pe=30, dt=2e-3, settle_strides=4, settle_tol=1e-4,
                                      width=0.01, samples_per_pe=2, fit="taylor",
                                      mean_spacing=0.3),
            iterations=1, down_iterations=1, horizon=0.7,
            margin_span=(-0.04, 0.04), margin_step=0.04, margin_refine_rounds=1,
            margin_refine_points=3, composite_rings=2,
            composite_choice="cover",  # the rule of the reference summaries (tests)
            trials=ThreeLinkTrialConfig(terrains=2, high=0.02, low=-0.02, min_length=0.3,
                                        max_length=0.5, validation=1))


class ThreeLinkExperiment(hzd_shaping.HzdExperiment):
    """The three-link spec: RABBIT's protocol, with a second (downhill) shaping branch."""

    walker_name, title, config_class = "threelink", "three-link biped", ThreeLinkConfig
    projections = ((0, 3, "stance hip: q_st vs dq_st"), (2, 5, "torso: q_torso vs dq_torso"))

    def branches(self):
        cfg = self.config
        return [engine.Branch("up", 1, cfg.incline_step, cfg.iterations, "shaping up",
                              retries=0, meta={"branch": "up"}),
                engine.Branch("down", 2, cfg.down_step, cfg.down_iterations, "shaping down",
                              retries=0, meta={"branch": "down"})]

    def summary(self, res):
        out = super().summary(res)
        del out["shaping_stopped"]
        return out | {"branches_stopped": res.stopped}


EXPERIMENT = ThreeLinkExperiment
run = ThreeLinkExperiment.start
