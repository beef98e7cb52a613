"""Reference summaries of the quick runs, and their comparison.

``tests/data/*_quick_summary.json`` hold the ``summary.json`` of each quick run as
computed before the experiments became specs of one engine; a run must reproduce it: the
same keys, names, outcomes and counts, and every number to a relative 1e-6 (what XLA's
code generation on another x86-64 CPU may change; on one machine they agree exactly).
The gait costs J (``cost``, ``cost_ratio_to_hzd``) were recomputed once, when J came to
end at the heel strike instead of at the end of its RK4 step; nothing else changed then.
"""

import json
import math
import os

#: keys whose values are timings or the machine's description, not results
IGNORED = ("wall_s", "platform")
RTOL = 1e-6
#: what runs gained after the references were recorded (tested on their own): the MFPT
#: phase's summary and configuration key, and its figure; the configuration's choice of
#: the composite's rule (the references' rule is the quick runs' ``cover``)
ADDED_KEYS = ("mfpt", "mfpt_std", "composite_choice", "step_halvings",
              "step_redraws", "composite_betas")
ADDED_FIGURES = ("mfpt_sigma.png",)


#: settings of nested configurations gained after some references were recorded (the
#: trials' validation terrains, RABBIT's reference has them, and their walk pieces; the
#: rings' verification)
ADDED_NESTED_KEYS = {"trials": ("validation", "validation_first_seed", "validation_walks",
                                "walk_tiles"), "ring": ("verify",)}


def without_added(summary: dict, reference: dict) -> dict:
    """``summary`` less :data:`ADDED_KEYS` (top level and config), the
    :data:`ADDED_NESTED_KEYS` that ``reference`` lacks and :data:`ADDED_FIGURES`: the part
    a reference recorded before them can be compared to."""
    out = {k: v for k, v in summary.items() if k not in ADDED_KEYS}
    out["config"] = {k: v for k, v in summary["config"].items() if k not in ADDED_KEYS}
    for part, added in ADDED_NESTED_KEYS.items():
        had = reference["config"].get(part, {})
        out["config"][part] = {k: v for k, v in out["config"][part].items()
                               if k in had or k not in added}
    out["figures"] = [f for f in summary["figures"] if f not in ADDED_FIGURES]
    return out


def reference(name: str) -> dict:
    path = os.path.join(os.path.dirname(__file__), "data", f"{name}_quick_summary.json")
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


def differences(a, b, where: str = "") -> list[str]:
    """Where ``a`` and ``b`` (JSON values) differ, beyond :data:`RTOL` for numbers."""
    if isinstance(a, dict) and isinstance(b, dict):
        keys_a, keys_b = set(a) - set(IGNORED), set(b) - set(IGNORED)
        out = [f"{where}: keys {sorted(keys_a ^ keys_b)}"] if keys_a != keys_b else []
        for k in sorted(set(a) & set(b)):
            if k not in IGNORED:
                out += differences(a[k], b[k], f"{where}.{k}")
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{where}: lengths {len(a)} != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True))
                for d in differences(x, y, f"{where}[{i}]")]
    numbers = (int, float)
    if (isinstance(a, numbers) and isinstance(b, numbers) and not isinstance(a, bool)
            and not isinstance(b, bool)):
        if a == b or math.isclose(a, b, rel_tol=RTOL, abs_tol=1e-12):
            return []
        return [f"{where}: {a!r} != {b!r}"]
    return [] if a == b else [f"{where}: {a!r} != {b!r}"]
