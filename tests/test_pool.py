"""The worker pool's assignment: balanced, deterministic, minimal movement on a death."""

from hypothesis import given, strategies as st

from margsuit.server.pipeline.pool import assign
from margsuit.skeleton.segments import SEGMENTS

KEYS = [f"suit{s}/{name}" for s in range(3) for name in SEGMENTS]


def test_every_key_is_assigned_and_load_is_balanced():
    result = assign(KEYS, ["a", "b", "c", "d"])
    assert set(result) == set(KEYS)
    loads = [list(result.values()).count(w) for w in "abcd"]
    assert max(loads) - min(loads) <= 1 + len(KEYS) % 4


def test_same_answer_whatever_the_order():
    assert assign(KEYS, ["b", "a"]) == assign(list(reversed(KEYS)), ["a", "b"])


@given(st.integers(min_value=2, max_value=6), st.integers(min_value=1, max_value=45))
def test_a_death_moves_mostly_the_dead_workers_keys(n_workers, n_keys):
    workers = [f"w{i}" for i in range(n_workers)]
    keys = KEYS[:n_keys]
    before = assign(keys, workers)
    after = assign(keys, workers[1:])
    assert set(after.values()) <= set(workers[1:])
    orphaned = sum(1 for w in before.values() if w == "w0")
    moved_others = sum(1 for k in keys if before[k] != "w0" and after[k] != before[k])
    # Keeping the load bound may move a few more when the bound itself changes.
    assert moved_others <= orphaned + n_workers


def test_a_death_in_the_usual_pool_moves_only_its_keys():
    workers = ["w0", "w1", "w2"]
    keys = KEYS[:15]
    before = assign(keys, workers)
    after = assign(keys, workers[:2])
    assert all(after[k] == before[k] for k in keys if before[k] != "w2")


def test_no_workers_no_assignment():
    assert assign(KEYS, []) == {}


def test_stages_listen_where_the_run_listens():
    """A worker on another machine reaches the stages through the addresses they gossip."""
    from margsuit.server.pipeline.stages import stage_listen_endpoint

    assert stage_listen_endpoint("tcp/127.0.0.1:7447") == "tcp/127.0.0.1:0"
    assert stage_listen_endpoint("tcp/0.0.0.0:7447") == "tcp/0.0.0.0:0"
    assert stage_listen_endpoint("tcp/[::1]:7447") == "tcp/[::1]:0"
