"""The report's statistics, tables and verdicts on hand-made metrics with known answers."""

import math
import warnings

import numpy as np
import pandas as pd
import pytest

from pipeline.config import ReportConfig
from pipeline.reporting.markdown import _md_table3, _md_table4, _md_timings
from pipeline.reporting.stats import mean_ci, paired, stars
from pipeline.reporting.summary import closed_loop_table, explained_table, table3, table4
from pipeline.reporting.verdicts import verdicts


def test_mean_ci_and_paired_test_match_hand_computation():
    est = mean_ci([1.0, 2.0, 3.0])
    # t_{0.975, 2} = 4.302653; sd = 1; half-width = 4.302653 / sqrt(3).
    assert est.mean == 2.0 and est.half_width == pytest.approx(4.302653 / math.sqrt(3), rel=1e-6)
    d = paired([2.0, 4.0, 6.0], [1.0, 2.0, 3.0])  # differences 1, 2, 3: t = 2 sqrt(3), df 2
    assert d.mean == 2.0 and d.p == pytest.approx(0.0741799, rel=1e-5)
    assert stars(d.p) == "" and stars(0.004) == "**" and stars(0.0004) == "***"


def test_no_test_below_three_pairs_and_no_interval_for_one():
    assert not paired([1.0, 2.0], [0.0, 0.5]).tested
    one = mean_ci([0.7])
    assert one.mean == 0.7 and math.isnan(one.low) and one.n == 1
    assert not paired([1.0, 2.0, 3.0], [0.0, 1.0, 2.0]).tested  # identical differences
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "mean of empty slice": no values, no estimate
        none = mean_ci([])
    assert math.isnan(none.mean) and math.isnan(none.low) and none.n == 0


def _metrics(seeds=(0, 1, 2), align_gain=(0.5, 0.3, -0.2), mse_gain=0.001):
    """Hand-made metrics: per head, causal = baseline + a known shift plus seed noise."""
    rows = []
    for h, head in enumerate(("cbm", "capsule", "attention")):
        for seed in seeds:
            noise = 0.01 * (seed - 1)
            base = {
                "mse": 0.010 + 0.001 * seed,
                "acc_Lead_Lag": 0.90,
                "acc_Climb_Dive": 0.85,
                "acc_all_Climb_Dive": 0.80,
                "alignment": 0.1 + noise,
                "phi_mu": 0.0,
            }
            rows.append({"head": head, "regime": "baseline", "seed": seed, **base})
            causal = dict(
                base,
                mse=base["mse"] + mse_gain + 0.0001 * seed,
                alignment=base["alignment"] + align_gain[h] + noise,
            )
            rows.append({"head": head, "regime": "causal", "seed": seed, **causal})
    return pd.DataFrame(rows)


def test_table3_delta_is_the_paired_difference():
    metrics = _metrics()
    table = table3(metrics, alpha=0.05)
    row = table[
        (table["head"] == "cbm") & (table["row"] == "delta") & (table["metric"] == "alignment")
    ]
    b = metrics[(metrics["head"] == "cbm") & (metrics["regime"] == "baseline")][
        "alignment"
    ].to_numpy()
    c = metrics[(metrics["head"] == "cbm") & (metrics["regime"] == "causal")][
        "alignment"
    ].to_numpy()
    from scipy import stats

    assert row["mean"].item() == pytest.approx(np.mean(c - b))
    assert row["p"].item() == pytest.approx(stats.ttest_rel(c, b).pvalue)
    causal = table[
        (table["head"] == "cbm") & (table["row"] == "causal") & (table["metric"] == "mse")
    ]
    expected = metrics.query("head == 'cbm' and regime == 'causal'")["mse"].mean()
    assert causal["mean"].item() == pytest.approx(expected)


def _loop(expert_in_cone=0.8, wrapper_drop=0.0, wrapper_end="time_limit"):
    rows = []
    for f in range(5):
        rows.append(
            {
                "head": "expert",
                "regime": "expert",
                "seed": -1,
                "flight_seed": 10000 + f,
                "in_cone": expert_in_cone,
                "safety_violations": 0,
                "termination": "time_limit",
            }
        )
        for head in ("cbm", "capsule", "attention"):
            for regime in ("baseline", "causal"):
                rows.append(
                    {
                        "head": head,
                        "regime": regime,
                        "seed": 0,
                        "flight_seed": 10000 + f,
                        "in_cone": expert_in_cone - wrapper_drop + 0.01 * f,
                        "safety_violations": 0,
                        "termination": wrapper_end if f == 0 else "time_limit",
                    }
                )
    return pd.DataFrame(rows)


def test_verdicts_follow_the_numbers():
    cfg = ReportConfig()
    metrics, loop = _metrics(), _loop()
    summary = pd.concat([table3(metrics, 0.05), closed_loop_table(loop, 0.05)], ignore_index=True)
    lines = verdicts(summary, loop, cfg)
    assert len(lines) == 4
    assert "**partly supported**" in lines[0]  # attention's alignment went down
    assert (
        "**supported**" in lines[1] and "**supported**" in lines[2] and "**supported**" in lines[3]
    )
    # Every head up and significant: H1 supported.
    up = _metrics(align_gain=(0.5, 0.3, 0.2))
    summary = pd.concat([table3(up, 0.05), closed_loop_table(loop, 0.05)], ignore_index=True)
    assert "**supported**" in verdicts(summary, loop, cfg)[0]
    # A wrapper that loses the cone, and an MSE rise past the tolerance.
    bad_loop = _loop(wrapper_drop=0.2)
    worse = _metrics(mse_gain=0.01)
    summary = pd.concat([table3(worse, 0.05), closed_loop_table(bad_loop, 0.05)], ignore_index=True)
    lines = verdicts(summary, bad_loop, cfg)
    assert "**not supported**" in lines[1] and "**not supported**" in lines[2]


def test_markdown_cells_carry_the_summary_numbers():
    metrics = _metrics()
    table = table3(metrics, 0.05)
    text = _md_table3(table)
    base = metrics.query("head == 'capsule' and regime == 'baseline'")["alignment"]
    est = mean_ci(base)
    assert "| capsule | baseline | " in text
    assert f"{est.mean:.3f} ± {est.half_width:.3f}" in text
    assert "(p=" in text and "n=3 < 3" not in text
    one_seed = table3(_metrics(seeds=(0,)), 0.05)
    assert "no test, n=1 < 3" in _md_table3(one_seed)


def test_h2_weighs_safety_ends_not_lost_leads():
    """Losing the lead is a task outcome the in-cone fraction already counts; hitting the
    ground is a safety failure whatever the in-cone fraction says."""
    cfg, metrics = ReportConfig(), _metrics()
    for end, verdict in (("lost_lead", "**supported**"), ("ground", "**not supported**")):
        loop = _loop(wrapper_end=end)
        summary = pd.concat(
            [table3(metrics, 0.05), closed_loop_table(loop, 0.05)], ignore_index=True
        )
        assert verdict in verdicts(summary, loop, cfg)[1], end


def test_table4_gives_accepts_as_count_and_fraction_and_fallback_in_percent():
    diag = {
        "coverage": 0.9865,
        "accepts_per_sample": 9937.9,
        "accepts_fraction": 0.6375,
        "ess": 561.0,
        "fallback_rate": 0.0135,
        "dist_min": 0.03,
        "dist_median": 1.42,
        "dist_p90": 2.06,
    }
    metrics = _metrics().assign(**diag)
    text = _md_table4(table4(metrics, 0.05))
    header = text.splitlines()[0]
    assert "accepts (count)" in header and "accepts (fraction)" in header and "fallback %" in header
    assert "| cbm | causal | 0.987 | 9937.9 | 0.637 | 561.0 | 1.35 |" in text


def test_explained_accuracy_skips_the_level_steps_and_alignment_their_nan_cos():
    # Four flown steps: the wrapper gets Climb/Dive right on the two labelled ones and wrong on
    # the two level ones (unlabelled, cos NaN there); Lead/Lag right on three of four.
    steps = pd.DataFrame(
        {
            "head": "cbm",
            "regime": "causal",
            "score_Lead_Lag": [1.0, 1.0, -1.0, 1.0],
            "concept_lead": [True, True, False, False],
            "score_Climb_Dive": [1.0, -1.0, 1.0, 1.0],
            "concept_climb": [True, False, False, False],
            "labelled_climb": [True, True, False, False],
            "cos_Lead": [0.5, 0.7, np.nan, np.nan],
            "cos_Lag": np.nan,
            "cos_Climb": [0.9, np.nan, np.nan, np.nan],
            "cos_Dive": [np.nan, 0.3, np.nan, np.nan],
            "phi_mu": 0.1,
        }
    )
    table = explained_table(steps, 0.05).set_index("metric")["mean"]
    assert table["acc_Climb_Dive"] == 1.0  # not 0.5: the level steps are not scored
    assert table["acc_Lead_Lag"] == 0.75
    assert table["alignment"] == pytest.approx((0.5 + 0.7 + 0.9 + 0.3) / 4)


def test_the_stage_times_list_every_stage_but_the_report_and_add_up():
    stages = ["expert", "rollouts", "labels", "donors", "ccwnet", "evaluate", "report"]
    timings = pd.DataFrame(
        {
            "stage": stages,
            "seconds": [60.0 * (i + 1) for i in range(7)],
            "peak_gib": [0.5, 1.0, 0.25, 3.0, 2.0, 1.5, 0.75],
            "finished_utc": ["t"] * 7,
        }
    )
    lines = _md_timings(timings).splitlines()
    assert [line.split(" | ")[0].lstrip("| ") for line in lines[2:]] == [*stages[:-1], "total"]
    assert lines[-1].startswith("| total | 21.0 | 3.00 (largest) |")  # 1 + 2 + ... + 6 minutes
    assert "| ccwnet | 5.0 | 2.00 |" in lines[6]


def test_mkl_branch_is_read_from_mkls_verbose_banner():
    from pipeline.reporting.reproduction import mkl_branch

    head = "MKL_VERBOSE oneMKL 2024.0 Update 2 Product build 20240605 for Intel(R) 64 architecture "
    avx2 = (
        head
        + "Intel(R) Advanced Vector Extensions 2 (Intel(R) AVX2) enabled processors, Lnx 2.60GHz lp64"
    )
    avx512 = (
        head
        + "Intel(R) Advanced Vector Extensions 512 (Intel(R) AVX-512) with support for INT8, BF16, "
        "FP16 (limited) instructions, and Intel(R) Advanced Matrix Extensions (Intel(R) AMX) enabled "
        "processors, Lnx 2.60GHz lp64 gnu_thread"
    )
    assert mkl_branch(avx2) == "AVX2"
    assert mkl_branch(avx512) == "AVX-512"
    # an AMD EPYC: MKL names no instruction set, only its generic branch's processors
    generic = head + "Intel(R) Architecture processors, Lnx 2.45GHz lp64 gnu_thread"
    assert mkl_branch(generic) == "Intel(R) Architecture"
    assert mkl_branch("MKL_VERBOSE something else") == "unknown"
