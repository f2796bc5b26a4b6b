"""The commands whose output the README quotes run end to end (tiny runs, real parts).

Not the figures themselves (those come from the full runs the README names): these guard
that ``ablate``, ``bench physics`` and the versus evaluator's other opponents and its
per-height report still run, write what they say, and report values that follow from the
rules (counts that must add up, the exact solver's optimum, the reachable positions).
"""

from __future__ import annotations

import json

import pytest

from jenga_viz.cli import main
from jenga_viz.tower import Tower

pytestmark = pytest.mark.timeout(240)


def _json(capsys) -> dict:
    """The command's JSON (one line, or indented as ``bench physics`` prints it)."""
    out = capsys.readouterr().out.strip()
    return json.loads(out[out.index("{"):] if out.startswith("{") else out.splitlines()[-1])


def test_ablate_writes_the_table_plots_and_the_sarsa_sizes(tmp_path, capsys) -> None:
    assert main(["ablate", "--levels", "3", "--seeds", "1", "--episodes", "5", "--eval-every", "5",
                 "--out", str(tmp_path), "--sarsa", "--sarsa-levels", "3", "--sarsa-episodes", "20", "--json"]) == 0
    summary = _json(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ablation-seed-3-levels.png", "ablation-seed.json",
                                                          "ablation-seed.md", "sarsa-20.md"]
    assert (tmp_path / "ablation-seed-3-levels.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    runs = json.loads((tmp_path / "ablation-seed.json").read_text())
    table = (tmp_path / "ablation-seed.md").read_text()
    assert runs and all(s in table for s in ("Dir, Heu", "w/o Dir, w/o Heu"))  # the four settings of Table 1
    (sarsa,) = summary["sarsa"]
    # 3 levels: 57 standing positions are reachable (the README's count); the exact optimum is 8.
    assert sarsa["levels"] == 3 and sarsa["episodes"] == 20 and sarsa["reachable"] == 57 and sarsa["optimum"] == 8
    assert 0 < sarsa["states"] <= sarsa["reachable"] and sarsa["state_actions"] >= sarsa["states"]
    assert 0 <= sarsa["greedy_moves"] <= sarsa["optimum"]
    assert f"| 3 | 20 | {sarsa['states']} | {sarsa['state_actions']} | 57 |" in (tmp_path / "sarsa-20.md").read_text()


def test_bench_physics_reports_timings_the_preview_and_the_agreement(capsys) -> None:
    assert main(["bench", "physics", "--games", "1", "--safe-games", "1", "--longest-games", "0", "--levels", "3",
                 "--tall-levels", "4", "--moves", "1", "--push-moves", "1", "--baseline", "wood", "--json"]) == 0
    r = _json(capsys)
    from jenga_viz.benchmarks.physics import TIMED
    from jenga_viz.physics import RECIPE

    assert r["recipe"] == RECIPE.name and r["levels"] == 3 and r["tall_levels"] == 4
    # --baseline: wood's timings measured in the same run, and each figure as a ratio, new / old.
    assert r["baseline"]["recipe"] == "wood" and set(r["ratios"]) == set(TIMED)
    assert r["ratios"]["teleport_move_s"] == pytest.approx(r["teleport_move_s"] / r["baseline"]["teleport_move_s"])
    for key in ("teleport_move_s", "tall_teleport_move_s", "push_move_s", "tap_move_s", "sim_per_wall_30fps",
                "preview_all_s"):
        assert r[key] > 0, key
    assert r["preview"]["moves"] == len(Tower.initial(3).legal_moves()) and r["preview"]["toppling"] == 0
    assert r["preview"]["tap_wall_s"] > 0
    legal, safe = r["agreement"]
    assert (legal["policy"], safe["policy"]) == ("legal", "safe")
    for study in (legal, safe):
        assert study["games"] == 1 and sum(study["confusion"]["zwick"].values()) == study["moves"] > 0
        assert sum(p["moves"] for p in study["per_pattern_left"].values()) == study["moves"]
    # A 3-level game of safe moves: the rules and the physics agree on every move, and no game of
    # standing moves is longer than the exact optimum (8).
    assert safe["zwick_agreement"] == 1.0 and 0 < safe["game_lengths"][0] <= 8
    assert r["deep_agreement"] == 1.0  # per move, over the safe and longest-line games
    assert legal["extract"] == safe["extract"] == "teleport"


def test_the_agreement_study_plays_its_games_with_taps() -> None:
    from jenga_viz.benchmarks.physics import agreement_study

    study = agreement_study(1, 5, 0, "longest", "tap")
    # Along the solver's longest line every tap stands (the 5-level optimum, 20 moves); then
    # only toppling moves are left, and pybullet topples the 21st too: every move agreed.
    assert study["extract"] == "tap" and study["game_lengths"] == [21]
    assert study["confusion"]["zwick"] == {"rules_stood_physics_stood": 20, "rules_fell_physics_fell": 1}
    assert study["zwick_agreement"] == study["com_agreement"] == 1.0
    with pytest.raises(ValueError, match="unknown extract mode"):
        agreement_study(1, 3, 0, "safe", "flick")


def test_eval_versus_against_itself_and_the_per_height_report(capsys) -> None:
    assert main(["eval", "--mode", "versus", "--levels", "6", "--opponent", "dqn", "--games", "2", "--json"]) == 0
    r = _json(capsys)
    assert r["opponent"] == "dqn" and r["start"] == "random"  # self-play games start from random positions
    assert r["games"] == 2 and r["wins"] + r["losses"] == 2 and r["per_height"]["6"]["games"] == 2
    assert main(["eval", "--mode", "versus", "--levels", "6-7", "--report", "--games", "2", "--positions", "5",
                 "--json"]) == 0
    table = _json(capsys)
    assert [row["levels"] for row in table["rows"]] == [6, 7]
    for row in table["rows"]:
        assert row["random_positions"] == row["safe_game_positions"] == 5
        assert row["vs_random_games"] == row["vs_solver_games"] == row["fresh_vs_solver_games"] == 2
        assert 0 <= row["random_positions_kept"] <= 5 and 0 <= row["vs_solver_wins"] <= 2
    # The shipped versus agent keeps the solver's value from winning positions (docs/versus.md).
    assert table["vs_solver_win_rate_from_winning"] == 1.0
