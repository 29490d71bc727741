"""NASA-TLX scoring (hand-computed) and the form."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.tlx import PAIRS, SCALES, TLXResponse, analyse_tlx, form_markdown, read_responses, write_responses

RATINGS = {"mental": 70, "physical": 20, "temporal": 50, "performance": 30, "effort": 60, "frustration": 40}


def first_of_each_pair() -> dict[tuple[str, str], str]:
    return {p: p[0] for p in PAIRS}


def test_raw_and_weighted_scores() -> None:
    r = TLXResponse(0, "N", RATINGS, first_of_each_pair())
    assert r.raw == pytest.approx(45.0)  # 270 / 6
    # weights: mental 5, physical 4, temporal 3, performance 2, effort 1, frustration 0
    assert r.weights == {"mental": 5, "physical": 4, "temporal": 3, "performance": 2, "effort": 1, "frustration": 0}
    assert r.weighted == pytest.approx(700.0 / 15.0)
    assert TLXResponse(0, "N", RATINGS).weighted is None


def test_validation() -> None:
    with pytest.raises(ValueError):
        TLXResponse(0, "N", {**RATINGS, "mental": 72})  # not a multiple of 5
    with pytest.raises(ValueError):
        TLXResponse(0, "N", {k: v for k, v in RATINGS.items() if k != "effort"})
    bad = first_of_each_pair()
    bad[PAIRS[0]] = "effort"
    with pytest.raises(ValueError):
        TLXResponse(0, "N", RATINGS, bad)


def test_csv_round_trip(tmp_path: Path) -> None:
    rs = [TLXResponse(0, "N", RATINGS, first_of_each_pair()), TLXResponse(1, "CBF", RATINGS)]
    path = write_responses(rs, tmp_path / "tlx.csv")
    back = read_responses(path)
    assert [(b.subject, b.condition, dict(b.ratings)) for b in back] == [
        (r.subject, r.condition, {k: float(v) for k, v in r.ratings.items()}) for r in rs
    ]
    assert back[0].weighted == pytest.approx(700.0 / 15.0) and back[1].weighted is None


def test_form_lists_all_scales_and_pairs() -> None:
    text = form_markdown(3, "CBF")
    for key in SCALES:
        assert f"({key})" in text
    assert text.count(" / ") == 15 and "subject: 3" in text


def test_analyse_tlx_uses_rm_anova() -> None:
    # mental demand lower with CBF for every subject, hand-made so the F test is clear
    rs = []
    for s, base in enumerate((60, 70, 50, 65)):
        for c, shift in (("N", 0), ("PRF", -5 if s % 2 else 5), ("CBF", -30)):
            ratings = {k: 50 for k in SCALES}
            ratings["mental"] = base + shift
            rs.append(TLXResponse(s, c, ratings))
    out = analyse_tlx(rs, ["N", "PRF", "CBF"])
    mental = out["mental"]
    assert mental is not None and mental.significant and mental.df_den == 6
    assert out["physical"] is not None and out["physical"].f != out["physical"].f  # constant data: F is NaN
