"""CALVIN's symbolic protocol and the chain generator."""

from __future__ import annotations

import collections

import numpy as np
import pytest

from robobert.evaluate import sequences
from robobert.evaluate.sequences import chains_per_state, generate_chains, sample_chains_for_state
from robobert.task_model import BLOCKS, CALVIN, CALVIN_TASK_ORDER, calvin_initial_states


def test_192_valid_initial_states():
    states = calvin_initial_states()
    assert len(states) == 192
    assert len({tuple(sorted(s.items())) for s in states}) == 192
    for s in states:
        where = [s[b] for b in BLOCKS]
        assert where.count("table") in (1, 2)
        assert where.count("slider_left") <= 1 and where.count("slider_right") <= 1
        assert s["grasped"] == 0 and s["led"] in (0, 1) and s["lightbulb"] in (0, 1)
    # every free combination of the four fixtures appears
    assert len({(s["led"], s["lightbulb"], s["slider"], s["drawer"]) for s in states}) == 16


def test_34_tasks_in_11_categories():
    assert len(CALVIN_TASK_ORDER) == 34 == len(set(CALVIN_TASK_ORDER))
    cats = collections.Counter(CALVIN.categories.values())
    assert len(cats) == 11
    assert cats[1] == 12  # rotate and push share one category
    assert CALVIN.categories["turn_on_led"] == CALVIN.categories["turn_off_lightbulb"]
    assert CALVIN.categories["lift_red_block_table"] != CALVIN.categories["lift_red_block_slider"]


def test_preconditions_and_effects():
    s = dict(led=0, lightbulb=1, slider="right", drawer="closed", red_block="table", blue_block="table",
             pink_block="slider_left", grasped=0)
    assert CALVIN.next_states(s, "close_drawer") == []
    assert CALVIN.apply(s, "open_drawer")["drawer"] == "open"
    assert CALVIN.next_states(s, "turn_on_lightbulb") == []
    lifted = CALVIN.apply(s, "lift_red_block_table")
    assert lifted["red_block"] == "grasped" and lifted["grasped"] == 1
    # nothing but placing/stacking while a block is held
    assert CALVIN.next_states(lifted, "open_drawer") == []
    # two blocks on the table could receive the held one: stacking is ambiguous, so not applicable
    two = CALVIN.apply(dict(s, pink_block="table"), "lift_red_block_table")
    assert len(CALVIN.next_states(two, "stack_block")) == 2
    assert not CALVIN.is_valid_chain(dict(s, pink_block="table"), ["lift_red_block_table", "stack_block"])
    stacked = CALVIN.apply(lifted, "stack_block")
    assert stacked["red_block"] == "stacked_top" and stacked["blue_block"] == "stacked_bottom"
    assert CALVIN.apply(stacked, "unstack_block")["red_block"] == "table"
    # the pink block sits on the slider's left side, reachable when the door is on the right
    assert CALVIN.apply(s, "lift_pink_block_slider")["pink_block"] == "grasped"
    assert CALVIN.next_states(dict(s, slider="left"), "lift_pink_block_slider") == []
    with pytest.raises(KeyError, match="unknown task"):
        CALVIN.next_states(s, "fly_away")


def test_chain_validity_rules():
    s = dict(led=0, lightbulb=0, slider="left", drawer="closed", red_block="table", blue_block="slider_right",
             pink_block="slider_left", grasped=0)
    ok = ("open_drawer", "push_into_drawer", "turn_on_led", "move_slider_right", "rotate_blue_block_left")
    assert not CALVIN.is_valid_chain(s, ok)  # blue is in the slider: it cannot be rotated
    ok = ("open_drawer", "push_into_drawer", "turn_on_led", "move_slider_right", "lift_red_block_drawer")
    assert CALVIN.is_valid_chain(s, ok)
    same_category = ("open_drawer", "push_into_drawer", "turn_on_led", "turn_on_lightbulb", "lift_red_block_drawer")
    assert not CALVIN.is_valid_chain(s, same_category)


def test_split_evenly():
    counts = chains_per_state(1000, 192)
    assert sum(counts) == 1000 and max(counts) - min(counts) == 1 and counts[:40] == [6] * 40


def test_per_state_sampling_is_deterministic_and_valid():
    state = CALVIN.initial_states[17]
    a = sample_chains_for_state(state, 4, seed=17)
    b = sample_chains_for_state(state, 4, seed=17)
    c = sample_chains_for_state(state, 4, seed=18)
    assert a == b and a != c
    for chain in a:
        assert len(chain) == 5 and CALVIN.is_valid_chain(state, chain)
    # a longer request extends the same stream
    assert sample_chains_for_state(state, 6, seed=17)[:4] == a


def test_generator_deterministic_without_cache():
    chains = generate_chains(192, use_disk_cache=False)
    assert [c.index for c in chains] == list(range(192))
    # one chain per state, the pairs shuffled by RandomState(0): chain k is state perm[k]'s first draw
    order = list(range(192))
    np.random.RandomState(0).shuffle(order)
    for k in (0, 1, 50, 191):
        state_id = order[k]
        assert chains[k].initial_state == CALVIN.initial_states[state_id]
        assert chains[k].tasks == sample_chains_for_state(CALVIN.initial_states[state_id], 1, seed=state_id)[0]
    assert len({tuple(sorted(c.initial_state.items())) for c in chains}) == 192


def test_the_1000_chains():
    chains = generate_chains(1000)  # disk-cached after the first run on a machine
    assert len(chains) == 1000 and [c.index for c in chains] == list(range(1000))
    per_state = collections.Counter(tuple(sorted(c.initial_state.items())) for c in chains)
    assert len(per_state) == 192 and set(per_state.values()) == {5, 6}
    for c in chains:
        cats = [CALVIN.categories[t] for t in c.tasks]
        assert len(set(cats)) == 5
        state = dict(c.initial_state)
        for task in c.tasks:
            state = CALVIN.apply(state, task)  # raises unless the precondition holds unambiguously
    # the shuffle spreads states: the first 50 chains start from many different states
    assert len({tuple(sorted(c.initial_state.items())) for c in chains[:50]}) >= 35
    assert len({t for c in chains for t in c.tasks}) == 34
    assert sequences.first_chains(7) == chains[:7]
    # the first chains of a state are that state's first draws, whatever the total
    first = chains[0]
    sid = list(CALVIN.initial_states).index(first.initial_state)
    assert first.tasks in sample_chains_for_state(first.initial_state, 6, seed=sid)


def _small_model():
    from robobert.task_model import SymbolicModel

    return SymbolicModel(CALVIN.task_order, CALVIN.categories, CALVIN.alternatives, CALVIN.initial_states[:6])


def test_disk_cache_round_trip_and_corruption(tmp_path, monkeypatch):
    monkeypatch.setenv("ROBOBERT_CACHE_DIR", str(tmp_path))
    model = _small_model()
    good = generate_chains(12, model=model)
    (cache,) = tmp_path.iterdir()
    sequences._generate.cache_clear()
    assert generate_chains(12, model=model) == good  # read back from disk
    cache.write_text('[{"index": 0, "initial_state": {}, "tasks": ["open_drawer"]}]')
    sequences._generate.cache_clear()
    assert generate_chains(12, model=model) == good  # a damaged cache is regenerated
    cache.write_text("not json")
    sequences._generate.cache_clear()
    assert generate_chains(12, model=model) == good


def test_bad_requests():
    with pytest.raises(ValueError):
        sequences.first_chains(0)
    with pytest.raises(ValueError):
        sequences.first_chains(1001)
    assert np.random.RandomState(0).permutation(3).tolist() == np.random.RandomState(0).permutation(3).tolist()


def test_same_chains_as_calvin_models_when_installed():
    """Where calvin_models imports (with robobert's pyhash stand-in when pyhash is missing), ``--env calvin``
    runs calvin_models' own generator; robobert's must give the same 1000 chains, in the same order."""
    from robobert.evaluate.calvin import calvin_models

    mod, why = calvin_models("calvin_agent.evaluation.multistep_sequences")
    if mod is None:
        pytest.skip(f"calvin_models' generator is not importable here ({why}); --env calvin would use robobert's")
    theirs = mod.get_sequences(1000)
    assert len(theirs) == 1000
    ours = generate_chains(1000)
    for (state, seq), chain in zip(theirs, ours):
        assert dict(state) == dict(chain.initial_state) and tuple(seq) == chain.tasks
