"""The target vocabulary: what ``run.target`` may say (a joint's contact-force statistic, a weighted
sum of them, the summed force of muscles) and its parser, which needs no trial (configuration
checks use it). ``targets`` resolves a spec on a trial and computes its statistic.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

JOINT_KINDS = ("hip", "knee", "ankle", "patellofemoral")


STATISTICS = ("peak", "impulse")


DIRECTIONS = ("high", "low")


TABLE_KEYS = ("joint", "terms", "muscles", "statistic", "direction")


#: what a configuration's ``run.target`` may be, for messages
TARGET_FORMS = ("'uniform', '<joint>_<peak|impulse>_<high|low>' (joint: hip, knee, ankle, patellofemoral), "
                "'force:<muscle>[+<muscle>...]_<peak|impulse>_<high|low>', or a table with one of "
                "joint / terms / muscles and statistic, direction")


class TargetError(ValueError):
    pass


@dataclass(frozen=True)
class TargetSpec:
    """What a target favours (no trial needed): the statistic of joints' contact forces
    (``joints``: (kind, coefficient) pairs) or of the summed force of ``muscles``."""

    statistic: Literal["peak", "impulse"]
    direction: Literal["high", "low"]
    joints: tuple[tuple[str, float], ...] = ()
    muscles: tuple[str, ...] = ()

    @property
    def sign(self) -> float:
        return 1.0 if self.direction == "high" else -1.0

    @property
    def unit(self) -> str:
        """The statistic's unit: a peak in body weights, an impulse (over the window) in BW s."""
        return "BW" if self.statistic == "peak" else "BW s"

    @property
    def name(self) -> str:
        """A readable name (the string form where one exists)."""
        tail = f"{self.statistic}_{self.direction}"
        if self.muscles:
            return f"force:{'+'.join(self.muscles)}_{tail}"
        if len(self.joints) == 1 and self.joints[0][1] == 1.0:
            return f"{self.joints[0][0]}_{tail}"
        terms = "+".join(f"{c:g}*{j}" for j, c in self.joints).replace("+-", "-")
        return f"({terms})_{tail}"


def parse_target(value: str | dict[str, Any]) -> TargetSpec | None:
    """``run.target`` -> a spec (None: the uniform target); ``TargetError`` says what is wrong."""
    if isinstance(value, str):
        return None if value == "uniform" else _parse_string(value)
    if isinstance(value, dict):
        return _parse_table(value)
    raise TargetError(f"a target is a string or a table, not {value!r}")


def _split_tail(text: str) -> tuple[str, str, str]:
    head, _, direction = text.rpartition("_")
    head, _, statistic = head.rpartition("_")
    if not head or statistic not in STATISTICS or direction not in DIRECTIONS:
        raise TargetError(f"{text!r} does not end in _<peak|impulse>_<high|low>")
    return head, statistic, direction


def _parse_string(text: str) -> TargetSpec:
    head, statistic, direction = _split_tail(text)
    if head.startswith("force:"):
        muscles = tuple(m for m in head[len("force:"):].split("+"))
        return _checked(TargetSpec(statistic, direction, muscles=muscles))
    return _checked(TargetSpec(statistic, direction, joints=((head, 1.0),)))


def _parse_table(table: dict) -> TargetSpec:
    unknown = sorted(set(table) - set(TABLE_KEYS))
    if unknown:
        raise TargetError(f"unknown target key(s) {', '.join(unknown)} (allowed: {', '.join(TABLE_KEYS)})")
    given = [k for k in ("joint", "terms", "muscles") if k in table]
    if len(given) != 1:
        raise TargetError("a target table needs exactly one of joint, terms, muscles")
    statistic, direction = table.get("statistic"), table.get("direction")
    if statistic not in STATISTICS or direction not in DIRECTIONS:
        raise TargetError(f"target statistic must be one of {STATISTICS} and direction one of {DIRECTIONS}, "
                          f"not {statistic!r}, {direction!r}")
    if "joint" in table:
        return _checked(TargetSpec(statistic, direction, joints=((table["joint"], 1.0),)))
    if "muscles" in table:
        muscles = table["muscles"]
        if isinstance(muscles, str) or not all(isinstance(m, str) for m in muscles):
            raise TargetError(f"target muscles must be a list of names, not {muscles!r}")
        return _checked(TargetSpec(statistic, direction, muscles=tuple(muscles)))
    terms = table["terms"]
    if not isinstance(terms, dict) or not terms:
        raise TargetError(f"target terms must be a table joint = coefficient, not {terms!r}")
    bad = [k for k, v in terms.items() if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v)]
    if bad:
        raise TargetError(f"target terms need finite numbers as coefficients ({', '.join(bad)})")
    if all(v == 0 for v in terms.values()):
        raise TargetError("target terms are all zero")
    return _checked(TargetSpec(statistic, direction, joints=tuple((k, float(v)) for k, v in terms.items())))


def _checked(spec: TargetSpec) -> TargetSpec:
    bad = [j for j, _ in spec.joints if j not in JOINT_KINDS]
    if bad:
        raise TargetError(f"unknown joint(s) {', '.join(map(repr, bad))} (one of {', '.join(JOINT_KINDS)})")
    if spec.muscles == () and not spec.joints or any(not m for m in spec.muscles):
        raise TargetError("a muscle target needs muscle names")
    return spec
