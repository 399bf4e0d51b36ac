"""The HIL radio channel per link: latency jitter with in-order delivery, Gilbert-Elliott
bursty loss, independent links, the defaults' independent model, and the ``[radio]`` keys'
validation."""

import numpy as np
import pytest

from firmware_py.hil import scenario
from firmware_py.hil.run import sim
from firmware_py.hil.world import radio


def frame(k: int) -> bytes:
    return k.to_bytes(8, "little")


def frames_in(data: bytes) -> list[int]:
    return [int.from_bytes(data[i:i + 8], "little") for i in range(0, len(data), 8)]


def received_per_frame(spec: radio.RadioSpec, n: int, seed: int = 0, listeners=("b", "c")) -> dict[str, set[int]]:
    """``n`` frames from ``a``, each read at once by every listener (latency 0): what each got."""
    net = radio.RadioNetwork(spec, np.random.default_rng(seed))
    a = net.port("a")
    ports = {name: net.port(name) for name in listeners}
    got: dict[str, set[int]] = {name: set() for name in listeners}
    for k in range(n):
        net.advance(k * 50_000)
        a.write(frame(k))
        for name, port in ports.items():
            got[name].update(frames_in(port.read()))
    return got


def bursts(received: set[int], n: int) -> list[int]:
    """The lengths of the runs of consecutive lost frames."""
    runs, run = [], 0
    for k in range(n):
        if k in received:
            if run:
                runs.append(run)
            run = 0
        else:
            run += 1
    return runs + ([run] if run else [])


def test_jitter_mean_extra_latency_and_no_reordering_within_a_link():
    spec = radio.RadioSpec(latency_s=0.02, jitter_s=0.03)
    net = radio.RadioNetwork(spec, np.random.default_rng(1))
    a, b = net.port("a"), net.port("b")
    extra_us, order = [], []
    for t_ms in range(2000 * 200):                 # 2000 frames, one every 200 ms, read every 1 ms
        t_us = t_ms * 1000
        net.advance(t_us)
        if t_ms % 200 == 0:
            a.write(frame(t_us))
        for sent in frames_in(b.read()):
            extra_us.append(t_us - sent - 20_000)
            order.append(sent)
    assert len(order) == 2000
    assert min(extra_us) >= 0
    mean_extra_s = (np.mean(extra_us) - 500.0) * 1e-6     # reads every 1 ms: half a tick late on average
    assert mean_extra_s == pytest.approx(0.03, rel=0.10)
    assert order == sorted(order)


def test_jitter_larger_than_the_frame_spacing_still_keeps_each_link_in_order():
    spec = radio.RadioSpec(latency_s=0.01, jitter_s=0.1)      # frames 20 ms apart, jitter 100 ms
    net = radio.RadioNetwork(spec, np.random.default_rng(2))
    a, b, c = net.port("a"), net.port("b"), net.port("c")
    arrived = {"b": {}, "c": {}}
    held = 0
    for t_ms in range(22 * 1000):                       # 1000 frames in 20 s, then 2 s to drain
        t_us = t_ms * 1000
        net.advance(t_us)
        if t_ms % 20 == 0 and t_ms < 20 * 1000:
            a.write(frame(t_us))
        for name, port in (("b", b), ("c", c)):
            batch = frames_in(port.read())
            held += len(batch) > 1                            # frames held back behind a late one
            for sent in batch:
                assert sent not in arrived[name] and t_us >= sent + 10_000
                arrived[name][sent] = t_us
    assert held > 0
    for got in arrived.values():
        assert list(got) == sorted(got) and len(got) == 1000
    assert sum(arrived["b"][k] != arrived["c"][k] for k in arrived["b"]) > 900   # each link its own delays


def test_a_late_frame_of_one_link_does_not_hold_back_another_links_frames():
    spec = radio.RadioSpec(jitter_s=0.2)
    net = radio.RadioNetwork(spec, np.random.default_rng(3))
    a, c, b = net.port("a"), net.port("c"), net.port("b")
    got = []
    for t_ms in range(10_000):
        t_us = t_ms * 1000
        net.advance(t_us)
        if t_ms % 50 == 0:
            a.write(frame(2 * t_us))                          # even: from a
            c.write(frame(2 * t_us + 1))                      # odd: from c
        got += frames_in(b.read())
    from_a = [k for k in got if k % 2 == 0]
    from_c = [k for k in got if k % 2 == 1]
    assert from_a == sorted(from_a) and from_c == sorted(from_c)
    assert got != sorted(got)                                 # the two links interleave freely


def test_injected_bytes_arrive_now_not_behind_the_frames_on_their_way():
    """Bytes from outside the fleet (an attacker, a fault) reach the port at once; a genuine
    frame sent before them but still in flight comes after them, when it is due."""
    net = radio.RadioNetwork(radio.RadioSpec(latency_s=0.1), np.random.default_rng(0))
    a, b = net.port("a"), net.port("b")
    net.advance(0)
    a.write(frame(1))                                         # due at 100 ms
    net.advance(50_000)
    net.inject(frame(2), to="b")
    assert frames_in(b.read()) == [2]
    net.advance(100_000)
    assert frames_in(b.read()) == [1]


def test_bursty_loss_fraction_and_mean_burst_length():
    n, p, burst = 60_000, 0.1, 5.0
    got = received_per_frame(radio.RadioSpec(loss_fraction=p, loss_burst_frames=burst), n, seed=4)
    for received in got.values():
        assert 1.0 - len(received) / n == pytest.approx(p, abs=0.01)
        assert np.mean(bursts(received, n)) == pytest.approx(burst, rel=0.10)


def test_independent_loss_has_the_geometric_burst_of_independent_draws():
    n, p = 60_000, 0.3
    got = received_per_frame(radio.RadioSpec(loss_fraction=p), n, seed=5)
    for received in got.values():
        assert 1.0 - len(received) / n == pytest.approx(p, abs=0.01)
        assert np.mean(bursts(received, n)) == pytest.approx(1.0 / (1.0 - p), rel=0.05)


def test_links_lose_independently():
    n, p = 60_000, 0.2
    got = received_per_frame(radio.RadioSpec(loss_fraction=p, loss_burst_frames=4.0), n, seed=6)
    lost_b = set(range(n)) - got["b"]
    lost_c = set(range(n)) - got["c"]
    assert lost_b != lost_c
    assert len(lost_b & lost_c) / n == pytest.approx(p * p, abs=0.01)    # not p: uncorrelated


def test_defaults_are_the_independent_model_draw_for_draw():
    n, p, latency_us = 5000, 0.25, 30_000
    assert radio.RadioSpec() == radio.RadioSpec(jitter_s=0.0, loss_burst_frames=1.0)
    spec = radio.RadioSpec(latency_s=latency_us * 1e-6, loss_fraction=p)
    net = radio.RadioNetwork(spec, np.random.default_rng(7))
    a, b, c = net.port("a"), net.port("b"), net.port("c")
    draws = np.random.default_rng(7).random(2 * n)            # one per frame and listener, b then c
    got = {"b": [], "c": []}
    for k in range(n):
        net.advance(k * 50_000)
        a.write(frame(k))
        net.advance(k * 50_000 + latency_us - 1)
        assert b.read() == c.read() == b""                    # nothing before the latency
        net.advance(k * 50_000 + latency_us)
        got["b"] += frames_in(b.read())
        got["c"] += frames_in(c.read())
    assert got["b"] == [k for k in range(n) if draws[2 * k] >= p]
    assert got["c"] == [k for k in range(n) if draws[2 * k + 1] >= p]
    assert net.frames_lost["a"] == int((draws < p).sum())


def test_the_keys_parse_and_reach_the_network():
    raw = {"followers": [{"name": "f1"}],
           "radio": {"latency_s": 0.02, "jitter_s": 0.01, "loss_fraction": 0.05, "loss_burst_frames": 3}}
    spec = scenario.from_dict(raw, "my.toml").radio
    assert (spec.jitter_s, spec.loss_burst_frames) == (0.01, 3.0)
    res = sim.run(scenario.from_dict(dict(raw, duration_s=20.0))).result["followers"][0]
    link = res["radio"]
    assert link["leader_states_received"] > 0.8 * 20 * 20 and link["decoder"]["radio"]["lost"] > 0
    assert res["separation_error_rms_last_quarter_m"] < 0.05


@pytest.mark.parametrize("table, words", [
    ({"jitter_s": -0.01}, ["[radio] jitter_s", "out of range (must be >= 0"]),
    ({"jitter_s": float("nan")}, ["[radio] jitter_s"]),
    ({"loss_burst_frames": 0.5}, ["[radio] loss_burst_frames", "must be >= 1"]),
    ({"loss_burst_frames": "long"}, ["[radio] loss_burst_frames"]),
    ({"loss_fraction": -0.1, "loss_burst_frames": 3.0}, ["[radio] loss_fraction"]),
    ({"loss_fraction": 1.0, "loss_burst_frames": 3.0}, ["[radio] loss_fraction"]),
    ({"loss_fraction": 0.6, "loss_burst_frames": 1.2}, ["[radio] loss_burst_frames", "loss_fraction"]),
    ({"burst_frames": 3.0}, ["[radio]", "'burst_frames'"]),
])
def test_invalid_keys_are_refused_naming_the_key(table, words):
    with pytest.raises(scenario.ScenarioError) as exc:
        scenario.from_dict({"followers": [{"name": "f1"}], "radio": table}, "my.toml")
    message = str(exc.value)
    assert message.startswith("my.toml")
    for word in words:
        assert word in message


@pytest.mark.parametrize("spec, key", [
    (radio.RadioSpec(jitter_s=-1.0), "jitter_s"),
    (radio.RadioSpec(loss_burst_frames=0.0), "loss_burst_frames"),
    (radio.RadioSpec(loss_fraction=1.0, loss_burst_frames=2.0), "loss_fraction"),
    (radio.RadioSpec(loss_fraction=0.9, loss_burst_frames=2.0), "loss_burst_frames"),
])
def test_the_network_refuses_a_channel_that_cannot_exist(spec, key):
    with pytest.raises(ValueError, match=key):
        radio.RadioNetwork(spec, np.random.default_rng(0))


def test_burst_transitions_give_the_stationary_loss_and_burst():
    good_bad, bad_good = radio.burst_transitions(0.1, 5.0)
    assert bad_good == pytest.approx(1 / 5.0)
    assert good_bad / (good_bad + bad_good) == pytest.approx(0.1)
