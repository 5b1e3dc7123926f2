"""tools/compare_pairs.py: paired counts, the exact sign test and the RR interval against
hand-computed references, and its refusals."""

import csv
from math import comb

import pytest
from scipy.stats import beta


@pytest.fixture(scope="module")
def tool(load_tool):
    return load_tool("compare_pairs")


def write_pairs(path, outcomes):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scene_id", "index", "rr"])
        for i, hit in enumerate(outcomes):
            w.writerow([f"pair-{i:03d}", i, "1.0" if hit else "0.0"])


def test_counts_sign_test_and_interval(tool, tmp_path, capsys):
    # 200 pairs: 170 both, 15 only A, 7 only B, 8 neither (a `synthetic` evaluation's discordance)
    a = [True] * 170 + [True] * 15 + [False] * 7 + [False] * 8
    b = [True] * 170 + [False] * 15 + [True] * 7 + [False] * 8
    write_pairs(tmp_path / "a.csv", a)
    write_pairs(tmp_path / "b.csv", b)
    r = tool.compare(tool.read_outcomes(tmp_path / "a.csv"), tool.read_outcomes(tmp_path / "b.csv"))
    assert (r["pairs"], r["both"], r["only_a"], r["only_b"], r["neither"]) == (200, 170, 15, 7, 8)
    # two-sided exact binomial on the 22 discordant pairs, by hand: 2 * P(X <= 7), X ~ Bin(22, 1/2)
    assert r["p_sign_test"] == pytest.approx(2 * sum(comb(22, k) for k in range(8)) / 2**22, rel=1e-9)
    assert r["rr_a"] == pytest.approx(185 / 200) and r["rr_b"] == pytest.approx(177 / 200)
    # Clopper-Pearson from its definition through the beta quantiles
    low, high = r["rr_a_ci"]
    assert low == pytest.approx(beta.ppf(0.025, 185, 16), rel=1e-6)
    assert high == pytest.approx(beta.ppf(0.975, 186, 15), rel=1e-6)
    assert tool.main([str(tmp_path / "a.csv"), str(tmp_path / "b.csv"), "--labels", "full", "geotr"]) == 0
    out = capsys.readouterr().out
    assert "full: RR 92.5 %" in out and "only full 15, only geotr 7" in out


def test_no_discordant_pairs_gives_p_one(tool):
    same = {f"p{i}": i % 3 == 0 for i in range(30)}
    r = tool.compare(same, dict(same))
    assert r["only_a"] == r["only_b"] == 0 and r["p_sign_test"] == 1.0


def test_refuses_different_pairs_and_foreign_files(tool, tmp_path, capsys):
    with pytest.raises(ValueError, match="different pairs"):
        tool.compare({"x": True, "y": False}, {"x": True, "z": False})
    (tmp_path / "other.csv").write_text("name,value\na,1\n")
    write_pairs(tmp_path / "a.csv", [True, False])
    assert tool.main([str(tmp_path / "a.csv"), str(tmp_path / "other.csv")]) == 2
    assert "expected columns scene_id and rr" in capsys.readouterr().err
    (tmp_path / "dup.csv").write_text("scene_id,rr\np,1\np,0\n")
    with pytest.raises(ValueError, match="twice"):
        tool.read_outcomes(tmp_path / "dup.csv")


def test_first_n_compares_a_prefix(tool, tmp_path, capsys):
    write_pairs(tmp_path / "short.csv", [True, False, True])
    write_pairs(tmp_path / "long.csv", [True, True, False, False, False])
    assert tool.main([str(tmp_path / "short.csv"), str(tmp_path / "long.csv"), "--first", "3"]) == 0
    assert "only A 1, only B 1" in capsys.readouterr().out
    assert tool.main([str(tmp_path / "short.csv"), str(tmp_path / "long.csv"), "--first", "4"]) == 2
    assert "--first 4, but" in capsys.readouterr().err
    assert tool.main([str(tmp_path / "short.csv"), str(tmp_path / "long.csv")]) == 2  # different pairs


def write_rows(path, rows):
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def test_paired_errors_signed_rank_against_a_hand_count(tool, tmp_path, capsys):
    # 6 pairs both register, A's RRE lower on 5 with |differences| of ranks 2..6 and higher on the
    # smallest one: W = 1. Exact two-sided p by hand = 2 * #{subsets of ranks 1..6 summing <= 1} / 2^6
    # = 2 * 2 / 64. RTE lower on all six: p = 2 / 64. A seventh pair only B registers is left out.
    rre_a = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 9.0]
    rre_b = [0.9, 1.2, 1.3, 1.4, 1.5, 1.6, 0.5]
    rows_a = [
        {
            "scene_id": f"p{i}",
            "rr": "1.0" if i < 6 else "0.0",
            "rre": rre_a[i],
            "rte": 0.01,
            "overlap": 0.15 if i < 2 else 0.6,
        }
        for i in range(7)
    ]
    rows_b = [
        {"scene_id": f"p{i}", "rr": "1.0", "rre": rre_b[i], "rte": 0.02 + 0.001 * i, "overlap": 0.15 if i < 2 else 0.6}
        for i in range(7)
    ]
    write_rows(tmp_path / "a.csv", rows_a)
    write_rows(tmp_path / "b.csv", rows_b)
    a, b = tool.read_rows(tmp_path / "a.csv"), tool.read_rows(tmp_path / "b.csv")
    e = tool.paired_errors(a, b)
    assert e["rre"]["pairs"] == e["rte"]["pairs"] == 6
    assert e["rre"]["p_wilcoxon"] == pytest.approx(4 / 64, rel=1e-9)
    assert e["rte"]["p_wilcoxon"] == pytest.approx(2 / 64, rel=1e-9)
    assert e["rre"]["a_lower"] == pytest.approx(5 / 6)
    assert e["rre"]["median_a"] == 1.0 and e["rre"]["median_b"] == pytest.approx(1.35)
    bands = tool.rr_by_overlap(a, b)
    assert [(r["low"], r["pairs"], r["rr_a"], r["rr_b"]) for r in bands] == [(0.1, 2, 1.0, 1.0), (0.5, 5, 0.8, 1.0)]
    assert tool.main([str(tmp_path / "a.csv"), str(tmp_path / "b.csv")]) == 0
    out = capsys.readouterr().out
    assert "rre on the 6 pairs both register" in out and "overlap [0.50, 1.00): 5 pairs, RR A 80.0 %, B 100.0 %" in out


def test_files_without_error_columns_give_no_error_view(tool):
    a = {"p0": {"scene_id": "p0", "rr": "1.0"}, "p1": {"scene_id": "p1", "rr": "0.0"}}
    assert tool.paired_errors(a, dict(a)) == {} and tool.rr_by_overlap(a, dict(a)) == []
