"""The 10 s margin test's batched walks: padding the batch changes no outcome."""

from manifold_control import simulate
from manifold_control.analysis import margins
from manifold_control.walkers import base


def test_walk_inclines_pads_the_batch_without_changing_outcomes(compass):
    x0 = compass.default_state()
    opts = simulate.SimOptions(dt=1e-2)
    # 3 inclines run in a batch of 4 (the last repeated); each outcome is its own walk's
    three = [-0.0525, 0.05, -0.3]
    codes = margins.walk_inclines(compass, simulate.ZeroPolicy(1), None, x0, three,
                                  seconds=3.0, options=opts)
    assert codes.shape == (3,)
    alone = [int(margins.walk_inclines(compass, simulate.ZeroPolicy(1), None, x0, [phi],
                                       seconds=3.0, options=opts)[0]) for phi in three]
    assert codes.tolist() == alone
    # the passive gait walks its own slope and fails on an uphill and a steep downhill
    assert alone[0] == base.RUNNING and alone[1] != base.RUNNING and alone[2] != base.RUNNING
