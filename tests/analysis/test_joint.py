"""The joint fit of m, c and the law (nanocal.analysis.joint, issue 34): it is kept only when it raises
the fit on the records it used and on their held-out part, and moves no parameter further than the
records determine; when it is not kept it says why and by how much.

The records are those of tests/data/independent_rig2 (an independent simulator, its truth.json beside
them); every number the tests compare with comes from that truth, not from nanocal.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from nanocal.analysis.joint import SAME_RATE_TOLERANCE, fit_plant_jointly, same_rate_records
from nanocal.model import ForceLaw, LawSide
from nanocal.records import read_record
from nanocal.workflows.calibrate import theory_model

RIG2 = Path(__file__).resolve().parents[1] / "data" / "independent_rig2"
TRUTH = json.loads((RIG2 / "truth.json").read_text())
KEYS = {"mass_kg": "m_kg", "damping_Ns_per_m": "c_Ns_per_m",
        **{f"errorL_{s}_N_per_m": f"errorL_{s}_N_per_m" for s in ("positive", "negative")},
        **{f"errorN_{s}": f"errorN_{s}" for s in ("positive", "negative")}}


def model_with(m, c, law):
    model = theory_model().with_linear(mass_kg=m, damping_Ns_per_m=c).replace(force_law=ForceLaw(*law))
    return model.with_linear(stiffness_N_per_m=model.law_small_signal_stiffness())


def truth_law():
    return (LawSide(TRUTH["errorL_positive_N_per_m"], TRUTH["errorN_positive"]),
            LawSide(TRUTH["errorL_negative_N_per_m"], TRUTH["errorN_negative"]))


@pytest.fixture(scope="module")
def records():
    steps = sorted((RIG2 / "steps").glob("step_*.csv.gz"))
    return {"prbs": read_record(RIG2 / "prbs.csv.gz"), "chirp": read_record(RIG2 / "chirp.csv.gz"),
            "wide": read_record(RIG2 / "wide.csv.gz"), "steps": [read_record(p, "closed") for p in steps]}


def test_records_whose_printed_time_stamps_round_their_rate_share_it(records):
    """The cause of issue 34's divergence: the PRBS's rate computed from its printed time stamps is not
    exactly 1000.0 Hz, and the joint fit kept only the records of exactly the first one's rate (the PRBS
    alone, 5 um, where errorN is not determined)."""
    every = [records["prbs"], records["chirp"], records["wide"], *records["steps"]]
    assert len({r.sample_rate_Hz for r in every}) > 1  # the folder does show the rounding
    same, other = same_rate_records(every)
    assert len(same) == len(every) and other == []
    other_rate = dataclasses.replace(records["chirp"], sample_rate_Hz=1000.0 * (1 + 100 * SAME_RATE_TOLERANCE))
    same, other = same_rate_records([records["prbs"], other_rate])
    assert same == [records["prbs"]] and other == [other_rate]


def test_the_joint_fit_on_every_record_recovers_the_truth_and_is_kept(records):
    """From m and c biased as identify's are on this folder (+0.2 %, +0.08 %) and the true law, the fit on
    every record returns m, c, errorL and errorN within 0.1 % of the generator's truth and is kept."""
    start = model_with(TRUTH["m_kg"] * 1.002, TRUTH["c_Ns_per_m"] * 1.0008, truth_law())
    every = [records["prbs"], records["chirp"], records["wide"], *records["steps"]]
    jf = fit_plant_jointly(start, every)
    assert jf.kept, jf.reasons
    for key, tkey in KEYS.items():
        assert jf.params[key] == pytest.approx(TRUTH[tkey], rel=1e-3), key
    d = jf.to_dict()
    assert d["kept"] is True and d["rejected_because"] is None and len(d["records"]) == len(every)
    c = d["checks"]
    assert c["held_out_fit"]["after"] > c["held_out_fit"]["before"]
    assert c["training_fit"]["after"] > c["training_fit"]["before"]
    assert all(r["passed"] for r in c["records"]) and all(m["passed"] for m in c["moves"].values())


def test_a_move_the_records_do_not_determine_is_rejected_with_its_size(records):
    """On the 5 um PRBS alone errorN is not determined (the cubic force is a few 1e-4 of the spring's at its
    largest motion): a fit that moves it beyond its stage's uncertainty (the feedforward tuning's, here
    1e-4) is refused, and the fit's dictionary names errorN and how many standard deviations it moved."""
    start = model_with(TRUTH["m_kg"] * 1.002, TRUTH["c_Ns_per_m"] * 1.0008, truth_law())
    prior = {"errorN_positive": 1e-4, "errorN_negative": 1e-4, "errorL_positive_N_per_m": 0.3,
             "errorL_negative_N_per_m": 0.3, "mass_kg": 1e-5, "damping_Ns_per_m": 1e-3}
    jf = fit_plant_jointly(start, [records["prbs"]], prior_sd=prior)
    d = jf.to_dict()
    assert d["kept"] is False
    moves = d["checks"]["moves"]
    bad = [k for k, m in moves.items() if not m["passed"]]
    assert bad and all(k.startswith("errorN") or k.startswith("errorL") for k in bad)
    for k in bad:
        m = moves[k]
        assert m["sigmas_stage"] > 3 and m["sigmas_joint"] < 3
        assert m["sigmas_stage"] == pytest.approx(abs(m["after"] - m["before"]) / prior[k])
        assert k in d["rejected_because"]
    # m is determined by the PRBS: its move (to the truth, from 0.2 % off) passes though many of its prior sd
    assert moves["mass_kg"]["passed"] and moves["mass_kg"]["sigmas_stage"] > 3
    assert moves["mass_kg"]["after"] == pytest.approx(TRUTH["m_kg"], rel=1e-3)


def test_a_joint_fit_that_worsens_a_record_is_rejected_and_says_which(records):
    """Two step records whose voltage is 5 % off (an amplifier set otherwise for them): the fit that
    follows them makes the wide record worse, and is refused naming the wide record and its held-out fit
    before and after."""
    start = model_with(TRUTH["m_kg"], TRUTH["c_Ns_per_m"], truth_law())

    def scaled(rec, k):
        frame = rec.frame.copy()
        frame["voltage_V"] = frame["voltage_V"] * k
        return dataclasses.replace(rec, frame=frame)

    big = [r for r in records["steps"] if abs(float(r.reference_m[-1])) > 0.9e-3]
    assert len(big) == 2
    jf = fit_plant_jointly(start, [records["wide"], *(scaled(r, 1.05) for r in big)])
    d = jf.to_dict()
    assert d["kept"] is False
    wide = d["checks"]["records"][0]
    assert wide["name"].endswith("wide.csv.gz") and not wide["passed"]
    assert wide["held_out_after"] < wide["held_out_before"] - 0.1
    assert "wide.csv.gz" in d["rejected_because"] and f"{wide['held_out_before']:.3f}" in d["rejected_because"]


def test_a_parameter_no_stage_estimated_moves_only_where_the_joint_fit_determines_it():
    """Without a stage's deviation (a resonance's parameters, a law the diagnosis folded): the issue's errorN
    1.6 -> 22.66 with the joint fit's own deviation 10 fails; a move of 10 of its own deviations passes, and so
    does a move within the noise of a value the joint fit determines to 0.07 %."""
    from nanocal.analysis.joint import _move

    assert not _move("errorN_positive", 1.6, 22.66, None, 10.0)["passed"]
    assert not _move("errorN_positive", 1.6, 22.66, None, float("nan"))["passed"]
    assert _move("errorN_positive", 1.6, 1.7, None, 0.01)["passed"]
    assert _move("frequency_hz", 150.0, 150.05, None, 0.1)["passed"]
    # with a stage's deviation: within 3 of it passes, beyond it only to a value the joint fit determines
    assert _move("mass_kg", 1.824, 1.8241, 1e-4, 1e-3)["passed"]
    assert not _move("mass_kg", 1.824, 1.9, 1e-4, 0.05)["passed"]
    assert _move("mass_kg", 1.824, 1.9, 1e-4, 1e-3)["passed"]
