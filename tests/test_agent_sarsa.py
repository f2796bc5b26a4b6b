"""The tabular SARSA baseline and the ablation driver (small budgets)."""

from __future__ import annotations

import pytest

from jenga_viz.agent.ablation import PAPER_TABLE1, run_one, table_markdown
from jenga_viz.agent.sarsa import SarsaAgent, reachable_states, train_sarsa
from jenga_viz.tower import Tower, reward, solo_outcome


def _brute_reachable(levels: int) -> int:
    seen = set()

    def walk(t: Tower) -> None:
        if t.levels in seen:
            return
        seen.add(t.levels)
        for m in t.legal_moves():
            nxt = t.play(m)
            if not nxt.collapsed:
                walk(nxt)

    walk(Tower.initial(levels))
    return len(seen)


def test_reachable_states_counts_every_standing_position():
    assert reachable_states(3) == _brute_reachable(3)
    assert reachable_states(4) == _brute_reachable(4)
    assert reachable_states(4, cap=10) is None


def test_sarsa_td_update_by_hand():
    agent = SarsaAgent(alpha=0.5, gamma=0.9, epsilon=0.0, seed=0)
    s = Tower.initial(3)
    a = agent.greedy(s)  # all zero: the first legal move
    assert a == s.legal_moves()[0]
    moves = agent.episode(3)
    # the first update: Q[s, a] = 0 + 0.5 * (r + 0.9 * Q[s', a'] - 0), with Q[s', a'] = 0 then
    s2 = s.play(a)
    r = reward(s2, 1, solo_outcome(s2).goal)
    assert agent.q[s.levels][a] == pytest.approx(0.5 * r)
    assert moves >= 1


def test_sarsa_solves_three_levels_and_its_table_grows_with_height():
    small = train_sarsa(3, episodes=250, count_reachable=False)
    assert small.greedy_moves == small.optimum == 8
    big = train_sarsa(6, episodes=250, count_reachable=False)
    assert big.states > small.states and big.state_actions > small.state_actions


def test_ablation_run_and_table():
    r = run_one(3, True, True, seed=0, episodes=30, preset="seed", eval_every_episodes=10)
    assert r["curve"] and 0 <= r["max_moves"] <= r["optimum"] == 8
    games = [c[0] for c in r["curve"]]   # validation once 10, 20, 30 games are over (8 play at once)
    assert len(games) == 3 and all(10 * (k + 1) <= g < 10 * (k + 1) + 8 for k, g in enumerate(games))
    r["setting"] = "Dir, Heu"
    five = run_one(5, False, True, seed=0, episodes=10, preset="seed", eval_every_episodes=10)
    five["setting"] = "w/o Dir, Heu"
    md = table_markdown({"heights": [3, 5], "runs": [r, five], "preset": "seed", "episodes": 30, "seeds": 1,
                         "eval_every_episodes": 10})
    rows = {line.split(" | ")[0].lstrip("| "): line.strip("| ").split(" | ") for line in md.splitlines()[2:6]}
    # Each run lands in its setting's row and its height's columns, beside the paper's figure
    # for that setting and height (none for 3 levels: Table 1 has 5 and 10).
    assert rows["Dir, Heu"][1:4] == [f"{r['max_moves']:.1f} ± 0.0", f"{r['final_moves']:.1f} ± 0.0", "–"]
    assert rows["Dir, Heu"][4:7] == ["–", "–", str(PAPER_TABLE1[5]["Dir, Heu"])]
    assert rows["w/o Dir, Heu"][4:7] == [f"{five['max_moves']:.1f} ± 0.0", f"{five['final_moves']:.1f} ± 0.0",
                                        str(PAPER_TABLE1[5]["w/o Dir, Heu"])]
    assert "Optimum: 3 levels 8, 5 levels 20." in md


@pytest.mark.slow
def test_bench_train_reaches_the_optimum(capsys):
    import json

    from jenga_viz.cli import main

    assert main(["bench", "train", "--levels", "6", "--repeats", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["reached"] == 1 and res["median_seconds"] > 0
