"""Replay buffer (core/replay.py): storage, ring wrap-around, duplicated samples, sampling, checkpoints."""
import io

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dynshield_ros.core.replay import ReplayBuffer


def _fill(buf: ReplayBuffer, n: int, start: int = 0) -> None:
    for i in range(start, start + n):
        buf.add(np.full(buf.obs_dim, i, np.float32), np.full(buf.act_dim, -i, np.float32), float(i),
                np.full(buf.obs_dim, i + 1, np.float32), i % 3 == 0, i % 5 == 0, cost=0.5 * i)


def _rewards(buf: ReplayBuffer) -> list:
    return buf._data[:len(buf), buf._cols["reward"]].tolist()


def test_sample_shapes_types_and_contents():
    buf = ReplayBuffer(100, 3, 2, seed=1)
    _fill(buf, 40)
    b = buf.sample(64)
    assert set(b) == {"obs", "act", "next_obs", "reward", "cost", "terminated", "truncated"}
    assert b["obs"].shape == (64, 3) and b["act"].shape == (64, 2) and b["next_obs"].shape == (64, 3)
    for key in ("reward", "cost", "terminated", "truncated"):
        assert b[key].shape == (64,) and b[key].dtype == torch.float32
    i = b["reward"]  # every column of a row belongs to the same transition
    assert torch.equal(b["obs"][:, 0], i) and torch.equal(b["act"][:, 1], -i)
    assert torch.equal(b["next_obs"][:, 2], i + 1) and torch.equal(b["cost"], 0.5 * i)
    assert torch.equal(b["terminated"], (i % 3 == 0).float()) and torch.equal(b["truncated"], (i % 5 == 0).float())
    assert int(i.max()) < 40


def test_ring_overwrites_oldest_and_len():
    buf = ReplayBuffer(10, 1, 1)
    _fill(buf, 25)
    assert len(buf) == 10 and buf.pos == 5
    assert sorted(_rewards(buf)) == list(range(15, 25))


def test_copies_add_identical_rows():
    buf = ReplayBuffer(10, 2, 1)
    buf.add([1, 2], [0.5], -1.0, [3, 4], True, False, cost=1.0, copies=3)
    assert len(buf) == 3
    assert np.array_equal(buf._data[0], buf._data[1]) and np.array_equal(buf._data[1], buf._data[2])


def test_uniform_sampling_covers_buffer():
    buf = ReplayBuffer(50, 1, 1, seed=0)
    _fill(buf, 50)
    counts = np.bincount(buf.sample(50_000)["reward"].numpy().astype(int), minlength=50)
    assert counts.min() > 800 and counts.max() < 1200  # expected 1000 each


def test_empty_sample_is_an_error():
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(5, 1, 1).sample(2)


def test_state_dict_roundtrip_weights_only():
    buf = ReplayBuffer(20, 2, 1, seed=3)
    _fill(buf, 27)
    f = io.BytesIO()
    torch.save(buf.state_dict(), f)
    f.seek(0)
    other = ReplayBuffer(20, 2, 1, seed=99)
    other.load_state_dict(torch.load(f, weights_only=True))
    assert len(other) == len(buf) and other.pos == buf.pos
    a, b = buf.sample(32), other.sample(32)  # same RNG state: same batch
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="obs_dim"):
        ReplayBuffer(20, 3, 1).load_state_dict(buf.state_dict())


@settings(max_examples=30, deadline=None)
@given(capacity=st.integers(1, 12), n=st.integers(0, 40), copies=st.integers(1, 3))
def test_ring_semantics(capacity, n, copies):
    buf = ReplayBuffer(capacity, 1, 1)
    written = []
    for i in range(n):
        buf.add([i], [0], float(i), [i], False, False, copies=copies)
        written += [i] * copies
    assert len(buf) == min(len(written), capacity)
    assert buf.pos == len(written) % capacity
    assert sorted(_rewards(buf)) == sorted(written[-capacity:] if written else [])


def test_the_device_storage_path_matches_the_numpy_one():
    """The torch-tensor storage used on a GPU (issue 27 item 15), run here on the CPU (there is no
    GPU on the test machines): the same rows, samples and checkpoints as the numpy storage."""
    host = ReplayBuffer(16, 3, 2, seed=5)
    dev = ReplayBuffer(16, 3, 2, seed=5)
    dev._host, dev._data = False, torch.zeros(dev._data.shape)  # as ReplayBuffer(..., device="cuda") stores
    for buf in (host, dev):
        _fill(buf, 20)  # wraps around
        buf.add(np.ones(3), np.zeros(2), 7.0, np.ones(3), True, False, copies=3)
    assert np.array_equal(host._data, dev._data.numpy()) and (host.pos, host.size) == (dev.pos, dev.size)
    a, b = host.sample(32), dev.sample(32)
    assert all(torch.equal(a[k], b[k]) for k in a)
    state = dev.state_dict()
    assert state["data"].device.type == "cpu" and torch.equal(state["data"], host.state_dict()["data"])
    again = ReplayBuffer(16, 3, 2, seed=0)
    again._host, again._data = False, torch.zeros(again._data.shape)
    again.load_state_dict(state)
    assert torch.equal(again.sample(8)["obs"], host.sample(8)["obs"])
