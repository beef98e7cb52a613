"""The paper's RABBIT experiment (Sec. IV-B) as a spec of the engine: ``reproduce rabbit``.

The protocol of :mod:`manifold_control.experiments.hzd_shaping` on RABBIT with the
paper's values:

1. The initial ring: 400 PEs fitted to the HZD controller of the shipped gait.
2. 20 shaping iterations uphill (+0.003 rad each): one pathwise-gradient step (eqs. 6-7)
   of eq. 8's value over 2 s on the previous ring's incline, eta = 0.1% of |G|, then
   relocation.
3. Margins (Fig. 4), Floquet multipliers and J of HZD, the initial ring, every iteration.
4. The composite (Fig. 3): up to three iterations chosen greedily on 30 validation
   terrains (beyond the paper; ``--protocol paper``: the three whose margins cover most
   of the rough terrain's range), or, with an *anchor*, the anchor plus its best partner.
5. The composite, HZD and every ring walk 30 seeded rough terrains of Fig. 3's kind.

Every number is a :class:`RabbitConfig` default; the choices the paper leaves open and
their measured effects are in the documentation (``docs/rabbit.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

from manifold_control.control import ring as ring_mod
from manifold_control.experiments import engine, hzd_shaping


@dataclass(frozen=True)
class RabbitTrialConfig(hzd_shaping.HzdTrials):
    """Rough terrains of Fig. 3's kind: 0 -> high -> low -> 0 in tiles ``step`` apart."""

    first_seed: int = 2000
    step: float = 0.025
    validation_first_seed: int = 3000


@dataclass(frozen=True)
class RabbitConfig(hzd_shaping.HzdConfig):
    """Every parameter of the RABBIT experiment, with the paper's values as defaults."""

    trials: RabbitTrialConfig = RabbitTrialConfig()

    @staticmethod
    def paper() -> RabbitConfig:
        """The paper's protocol (``--protocol paper``): the defaults, with the composite's
        rings chosen by their margins (the anchor, beyond the paper, is off)."""
        return RabbitConfig(composite_choice="cover")

    @staticmethod
    def quick() -> RabbitConfig:
        """A small run for tests and demos: 2 iterations, 40 PEs, short horizons, forward
        sensitivities (their compilation is ~6x shorter than reverse mode's: 48 s against
        285 s for this ring, measured under load)."""
        return RabbitConfig(
            ring=ring_mod.RingOptions(n_pe=40, dt=2e-3, settle_strides=4, settle_tol=1e-4,
                                      width=0.01, samples_per_pe=2, fit="taylor",
                                      mean_spacing=0.3),
            iterations=2, horizon=0.7, gradient_method="forward",
            margin_span=(-0.05, 0.05), margin_step=0.05,
            margin_refine_rounds=1, margin_refine_points=3, composite_rings=2,
            composite_choice="cover",  # the rule of the reference summaries (tests)
            # with an anchor (tests): as many PEs as the rings, to reuse their programs
            anchor_pe=40, partner_candidates=2,
            trials=RabbitTrialConfig(terrains=2, high=0.025, low=-0.025, min_length=0.3,
                                     max_length=0.5, validation=1),
            # the MFPT phase is the compass run's code; its compilations would add minutes
            mfpt=engine.MfptConfig(stride_budget=0, rings="chosen"))



class RabbitExperiment(hzd_shaping.HzdExperiment):
    """The RABBIT spec: one uphill shaping branch, iterations named ``iter_NN``."""

    walker_name, title, config_class = "rabbit", "RABBIT", RabbitConfig
    projections = ((0, 5, "torso-stance thigh: q31 vs dq31"),
                   (3, 8, "swing knee: q42 vs dq42"))

    def ring_name(self, branch, k):
        return f"iter_{k:02d}"


EXPERIMENT = RabbitExperiment
run = RabbitExperiment.start
