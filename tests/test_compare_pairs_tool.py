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
    # 200 pairs: 170 both, 15 only A, 7 only B, 8 neither (session 14's `synthetic` discordance)
    a = [True] * 170 + [True] * 15 + [False] * 7 + [False] * 8
    b = [True] * 170 + [False] * 15 + [True] * 7 + [False] * 8
    write_pairs(tmp_path / "a.csv", a)
    write_pairs(tmp_path / "b.csv", b)
    r = tool.compare(tool.read_outcomes(tmp_path / "a.csv"), tool.read_outcomes(tmp_path / "b.csv"))
    assert (r["pairs"], r["both"], r["only_a"], r["only_b"], r["neither"]) == (200, 170, 15, 7, 8)
    # two-sided exact binomial on the 22 discordant pairs, by hand: 2 * P(X <= 7), X ~ Bin(22, 1/2)
    assert r["p_sign_test"] == pytest.approx(2 * sum(comb(22, k) for k in range(8)) / 2 ** 22, rel=1e-9)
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
