"""NASA Task Load Index (Hart & Staveland 1988) for studies with real people.

The paper's subjects filled in the NASA-TLX after each condition's block (Sec. IV-C).
This module gives the form (:func:`form_markdown`), a response type with validation
(:class:`TLXResponse`), scoring (raw TLX = mean of the six ratings; weighted TLX = sum
of weight x rating / 15 from the 15 pairwise comparisons), CSV storage, and the paper's
analysis per subscale (rmANOVA F(2,22) + Tukey via :mod:`sim.stats`).

Ratings are on the 21-gradation scale 0..100 in steps of 5 (0 = very low; for
Performance 0 = perfect, 100 = failure). The simulated study produces no TLX responses.
"""

from __future__ import annotations

import csv
import itertools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from sim.stats import AnovaResult, rm_anova

__all__ = [
    "PAIRS",
    "SCALES",
    "TLXResponse",
    "analyse_tlx",
    "form_markdown",
    "read_responses",
    "write_responses",
]

#: The six subscales and their questions (NASA TLX paper-and-pencil version).
SCALES: dict[str, str] = {
    "mental": "Mental Demand: How mentally demanding was the task?",
    "physical": "Physical Demand: How physically demanding was the task?",
    "temporal": "Temporal Demand: How hurried or rushed was the pace of the task?",
    "performance": "Performance: How successful were you in accomplishing what you were asked to do? (0 = perfect, 100 = failure)",  # noqa: E501
    "effort": "Effort: How hard did you have to work to accomplish your level of performance?",
    "frustration": "Frustration: How insecure, discouraged, irritated, stressed and annoyed were you?",
}

#: The 15 pairwise comparisons of the weighting step.
PAIRS: tuple[tuple[str, str], ...] = tuple(itertools.combinations(SCALES, 2))


@dataclass(frozen=True)
class TLXResponse:
    """One subject's TLX for one condition: ``ratings`` 0..100 (steps of 5) per scale and
    optionally ``choices``, the scale picked in each of the 15 :data:`PAIRS`."""

    subject: int
    condition: str
    ratings: Mapping[str, float]
    choices: Mapping[tuple[str, str], str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        missing = set(SCALES) - set(self.ratings)
        extra = set(self.ratings) - set(SCALES)
        if missing or extra:
            raise ValueError(f"TLX ratings: missing {sorted(missing)}, unknown {sorted(extra)}")
        for k, v in self.ratings.items():
            if not (0 <= v <= 100) or abs(v / 5 - round(v / 5)) > 1e-9:
                raise ValueError(f"TLX rating {k}={v}: must be 0..100 in steps of 5")
        if self.choices:
            if set(self.choices) != set(PAIRS):
                raise ValueError("TLX weights: need a choice for each of the 15 pairs")
            for pair, pick in self.choices.items():
                if pick not in pair:
                    raise ValueError(f"TLX weights: choice {pick!r} is not in pair {pair}")

    @property
    def weights(self) -> dict[str, int]:
        """Times each scale was chosen (sums to 15); empty without choices."""
        if not self.choices:
            return {}
        w = dict.fromkeys(SCALES, 0)
        for pick in self.choices.values():
            w[pick] += 1
        return w

    @property
    def raw(self) -> float:
        """Raw TLX: the unweighted mean of the six ratings (0..100)."""
        return sum(self.ratings.values()) / len(SCALES)

    @property
    def weighted(self) -> float | None:
        """Weighted TLX: sum(weight * rating) / 15 (0..100); None without choices."""
        w = self.weights
        if not w:
            return None
        return sum(w[k] * self.ratings[k] for k in SCALES) / 15.0


def form_markdown(subject: int | str = "", condition: str = "") -> str:
    """A printable form: six 0-100 scales and the 15 pairwise comparisons."""
    lines = [f"# NASA-TLX   subject: {subject}   condition: {condition}", "",
             "## Part 1: ratings (mark one of the 21 ticks, 0 = very low ... 100 = very high)", ""]  # fmt: skip
    ticks = "|" + "|".join(["-"] * 20) + "|"
    for key, question in SCALES.items():
        lines += [f"**{question}**", "", f"`Low {ticks} High`   rating: ____  ({key})", ""]
    lines += ["## Part 2: for each pair, circle the factor that contributed more to the workload", ""]
    for i, (a, b) in enumerate(PAIRS, 1):
        lines.append(f"{i:2d}. {a}  /  {b}")
    return "\n".join(lines) + "\n"


def write_responses(responses: Iterable[TLXResponse], path: str | Path) -> Path:
    """CSV: subject, condition, six ratings, the 15 choices (``a|b`` columns)."""
    path = Path(path)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["subject", "condition", *SCALES, *(f"{a}|{b}" for a, b in PAIRS)])
        for r in responses:
            w.writerow([r.subject, r.condition, *(r.ratings[k] for k in SCALES),
                        *(r.choices.get(p, "") for p in PAIRS)])  # fmt: skip
    return path


def read_responses(path: str | Path) -> list[TLXResponse]:
    """Read responses written by :func:`write_responses` (choices optional)."""
    out: list[TLXResponse] = []
    with Path(path).open(newline="") as fh:
        for row in csv.DictReader(fh):
            choices = {p: row[f"{p[0]}|{p[1]}"] for p in PAIRS if row.get(f"{p[0]}|{p[1]}")}
            out.append(
                TLXResponse(int(row["subject"]), row["condition"], {k: float(row[k]) for k in SCALES}, choices)
            )
    return out


def analyse_tlx(responses: Sequence[TLXResponse], conditions: Sequence[str]) -> dict[str, AnovaResult | None]:
    """rmANOVA (+ Tukey if significant) per subscale and for the raw TLX, as the paper did."""
    rows = [{"subject": r.subject, "condition": r.condition, **r.ratings, "raw": r.raw} for r in responses]
    df = pd.DataFrame(rows)
    out: dict[str, AnovaResult | None] = {}
    for scale in [*SCALES, "raw"]:
        wide = df.pivot_table(index="subject", columns="condition", values=scale, aggfunc="mean")
        wide = wide.reindex(columns=list(conditions))
        out[scale] = rm_anova(None, scale, conditions, means=wide)
    return out
