"""The one game driver, as played games: the record after every move, on the rules and on pybullet."""

from __future__ import annotations

import pytest

from jenga_viz.agent.driver import Choice, PhysicsWorld, RulesWorld, play_game
from jenga_viz.tower import Tower, versus_outcome


def scripted(moves):
    """A policy that plays ``moves`` in order (and has nothing left after them)."""
    it = iter(moves)

    def choose(tower, tried):
        return Choice(next(it, None))

    return choose


def test_a_solo_game_counts_moves_that_stood_move_by_move():
    seen = []
    world = RulesWorld(Tower.from_layout("111 111 111"))
    record = play_game(world, scripted([(0, 0), (1, 0), (0, 2), (1, 2)]),
                       on_move=lambda move, played, rec: seen.append((move, played.tower.layout(), rec.moves)))
    assert seen == [((0, 0), "100 111 111 011", 1),
                    ((1, 0), "110 111 011 011", 2),
                    ((0, 2), "111 111 011 010", 3),        # the top is full: level 2 becomes takeable
                    ((1, 2), "100 111 111 010 010", 4)]
    assert record.moves == 4 and record.stuck and not record.collapsed  # the script ran out, a safe move was left
    assert record.history == [(0, 0), (1, 0), (0, 2), (1, 2)] and record.tower.layout() == "100 111 111 010 010"


def test_a_solo_game_ends_when_no_safe_move_is_left():
    record = play_game(RulesWorld(Tower.initial(3)), lambda tower, tried: Choice(tower.safe_moves()[-1]))
    assert not record.stuck and not record.collapsed and not record.tower.has_safe_move()
    assert record.moves == len(record.history) > 0


def test_a_toppling_move_ends_the_game_and_does_not_count():
    record = play_game(RulesWorld(Tower.initial(3)), scripted([(0, 0), (0, 1)]))
    assert record.collapsed and record.moves == 1 and record.history == [(0, 0), (0, 1)]


def test_a_policy_with_nothing_left_is_stuck_and_stop_ends_the_game_early():
    record = play_game(RulesWorld(Tower.initial(4)), scripted([(0, 0)]))
    assert record.stuck and record.moves == 1
    calls = []
    record = play_game(RulesWorld(Tower.initial(4)), scripted([(0, 0), (0, 2)]),
                       stop=lambda: calls.append(1) or len(calls) > 1)
    assert record.stopped and record.moves == 1


def test_a_versus_game_alternates_players_and_ends_at_the_outcome():
    players = []

    def policy_of(player):
        def choose(tower, tried):
            players.append(player)
            return Choice(tower.safe_moves()[0] if tower.safe_moves() else tower.legal_moves()[0])
        return choose

    record = play_game(RulesWorld(Tower.initial(4)), policy_of, "versus")
    assert players == [i % 2 for i in range(len(players))]
    assert versus_outcome(record.tower, fell=record.collapsed).over


@pytest.mark.timeout(300)
def test_on_pybullet_a_stopped_careful_push_is_counted_and_the_player_tries_another():
    from jenga_viz.physics import PhysicsTower

    # 12 levels, seed 0: a careful push of (6, 0) stops (a tight block: it carries the level above).
    phys = PhysicsTower.from_tower(Tower.initial(12), seed=0)
    tries = []

    def choose(tower, tried):
        tries.append(set(tried))
        return Choice([(6, 0), (0, 0), None][len(tries) - 1])

    try:
        record = play_game(PhysicsWorld(phys, "push", careful=True), choose)
    finally:
        phys.close()
    assert tries == [set(), {(6, 0)}, set()]  # the stopped block is excluded until a move comes out
    assert record.abandoned == 1 and record.history == [(0, 0)] and record.moves == 1
    assert record.stuck and not record.collapsed


def test_a_checked_agent_that_has_tried_every_legal_move_is_stuck_not_in_an_error():
    """The checked policy once asked checked_move to rank an empty set, which raised "no legal
    move is left to check" (``eval --checked --extract push`` after every push had stopped). The
    played game is the slow test below."""
    from jenga_viz.agent.api import Agent
    from jenga_viz.agent.checked import TowerPreviews
    from jenga_viz.agent.driver import checked
    from jenga_viz.physics import PhysicsTower

    phys = PhysicsTower.from_tower(Tower.initial(4), seed=0)
    try:
        policy = checked(Agent.load(levels=4), TowerPreviews(phys, "push", careful=True))
        legal = phys.tower.legal_moves()
        assert policy(phys.tower, frozenset(legal)) == Choice(None)
        assert policy(phys.tower, frozenset(legal[1:])).move == legal[0]  # one left: it is checked
    finally:
        phys.close()


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_checked_agent_whose_every_push_stops_ends_stuck_not_in_an_error():
    """tests/test_app_physics.py's tight position (seed 0, careful pushes): after (4, 1) every
    push stops. The checked agent tries each (its previews say they only stop) and is then stuck;
    it once raised "no legal move is left to check" (``eval --checked --extract push``)."""
    from jenga_viz.agent.api import Agent
    from jenga_viz.agent.checked import TowerPreviews
    from jenga_viz.agent.driver import checked
    from jenga_viz.physics import PhysicsTower

    phys = PhysicsTower.from_layout("111 111 011 101 010 010", seed=0)
    try:
        assert not phys.extract((4, 1), mode="push", careful=True).abandoned
        legal = phys.tower.legal_moves()
        record = play_game(PhysicsWorld(phys, "push", careful=True),
                           checked(Agent.load(levels=4), TowerPreviews(phys, "push", careful=True)))
    finally:
        phys.close()
    assert record.stuck and not record.collapsed and record.moves == 0
    assert record.abandoned == len(legal) and record.history == []
