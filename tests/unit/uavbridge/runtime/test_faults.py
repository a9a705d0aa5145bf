"""Fault injection (uavbridge.runtime.faults): each sample's fate is the documented draw of
(seed, receiver, sender, relative stamp); reproducible, independent of arrival order and
take-off length; delivery order of jittered / held-back / duplicated samples; the CLI
flags round-trip through FaultConfig.to_argv."""

import argparse
import random

import numpy as np
import pytest

from matrix_helpers import sample
from uavbridge.errors import UserError
from uavbridge.cli import args as cli_args
from uavbridge.runtime.faults import FaultConfig, FaultInjector, fault_draw
from uavbridge.runtime.wire import SequenceGate, WireError

STAMPS = range(0, 40_000, 100)


def fates(inj: FaultInjector, stamps, origin=0, sender=3):
    out = {}
    for k in stamps:
        d = inj.draw(sample(sender, k), origin)
        out[k - origin] = d
    return out


def test_draw_is_the_documented_generator():
    cfg = FaultConfig(loss=0.2, jitter_s=0.3, reorder=0.1, duplicate=0.15, seed=7)
    for k in (0, 100, 4200, 39_900):
        u = np.random.default_rng([7, 2, 3, k]).random(4)  # (seed, receiver, sender, stamp)
        d = fault_draw(cfg, 2, 3, k)
        assert d.lost == (u[0] < 0.2)
        if not d.lost:
            assert d.extra_delay_ms == round(u[1] * 300) and d.held_back == (u[2] < 0.1) and d.duplicated == (u[3] < 0.15)


def test_exact_sets_reproducible_and_seeded():
    cfg = FaultConfig(loss=0.3, reorder=0.2, duplicate=0.2, seed=1)
    a, b = fates(FaultInjector(cfg, salt=2), STAMPS), fates(FaultInjector(cfg, salt=2), STAMPS)
    assert a == b
    lost = {k for k, d in a.items() if d.lost}
    assert lost == {k for k in STAMPS if np.random.default_rng([1, 2, 3, k]).random() < 0.3}
    assert 0.25 < len(lost) / len(STAMPS) < 0.35
    dup = {k for k, d in a.items() if d.duplicated}
    held = {k for k, d in a.items() if d.held_back}
    assert 0.1 < len(dup) / (len(STAMPS) - len(lost)) < 0.3 and 0.1 < len(held) / (len(STAMPS) - len(lost)) < 0.3
    other = fates(FaultInjector(FaultConfig(loss=0.3, reorder=0.2, duplicate=0.2, seed=2), salt=2), STAMPS)
    assert {k for k, d in other.items() if d.lost} != lost
    receiver3 = fates(FaultInjector(cfg, salt=3), STAMPS)
    assert {k for k, d in receiver3.items() if d.lost} != lost


def test_fate_depends_on_the_sample_not_on_history_or_arrival_order():
    cfg = FaultConfig(loss=0.3, jitter_s=0.2, reorder=0.2, duplicate=0.2, seed=4)
    a = fates(FaultInjector(cfg, salt=1), STAMPS, origin=0)
    shifted = fates(FaultInjector(cfg, salt=1), [k + 3700 for k in STAMPS], origin=3700)  # longer take-off
    assert a == shifted
    inj = FaultInjector(cfg, salt=1)
    order = list(STAMPS)
    random.Random(0).shuffle(order)
    assert fates(inj, order) == a


def test_loss_draw_is_unchanged_by_the_new_faults():
    """Loss is the generator's first draw: a loss-only flight loses what it always lost."""
    old = FaultConfig(loss=0.3, seed=4)
    new = FaultConfig(loss=0.3, seed=4, jitter_s=0.5, reorder=0.3, duplicate=0.3)
    inj_old, inj_new = FaultInjector(old, 2), FaultInjector(new, 2)
    assert [inj_old.admit(sample(1, k)) for k in STAMPS] == [not inj_new.draw(sample(1, k)).lost for k in STAMPS]


def deliver(cfg: FaultConfig, stamps, sender=1):
    """Offer one sample per step and release at each step: [(now_ms, stamp_ms), ...]."""
    inj = FaultInjector(cfg, salt=2, step_ms=100)
    out = []
    for k in stamps:
        out += [(k, s.stamp_ms) for s in inj.offer(sample(sender, k))]
        out += [(k, s.stamp_ms) for s in inj.release(k)]
    return inj, out


def test_delay_and_jitter_release_times():
    cfg = FaultConfig(delay_s=0.2, jitter_s=0.35, seed=3)
    inj, out = deliver(cfg, STAMPS)
    for now, stamp in out:
        d = fault_draw(cfg, 2, 1, stamp)
        due = stamp + 200 + d.extra_delay_ms
        assert now >= due and now - due < 100  # released at the first control instant after it is due
    assert len(out) == len([k for k in STAMPS if k + 200 + fault_draw(cfg, 2, 1, k).extra_delay_ms <= STAMPS[-1]])
    stamps = [s for _, s in out]
    assert stamps != sorted(stamps)  # jitter lets later samples overtake earlier ones


def test_held_back_sample_arrives_right_after_its_successor():
    cfg = FaultConfig(reorder=0.3, seed=9)
    inj, out = deliver(cfg, STAMPS)
    held = [k for k in STAMPS if fault_draw(cfg, 2, 1, k).held_back]
    assert held and inj.counts["held_back"] == len(held)
    stamps = [s for _, s in out]
    assert set(stamps) == set(STAMPS) - ({STAMPS[-1]} & set(held))  # all but a last one still held
    for k in held:
        if k == STAMPS[-1]:
            continue
        i = stamps.index(k)
        if k + 100 in stamps and k + 100 not in held:
            assert stamps[i - 1] == k + 100  # its successor first, then it
    gate = SequenceGate(1000)
    dropped = 0
    for s in stamps:
        try:
            gate.accept(sample(1, s), None)
        except WireError as exc:
            assert exc.reason == "out_of_order"
            dropped += 1
    assert 0 < dropped <= len(held)


def test_duplicates_come_in_pairs():
    cfg = FaultConfig(duplicate=0.25, seed=2)
    inj, out = deliver(cfg, STAMPS)
    dup = {k for k in STAMPS if fault_draw(cfg, 2, 1, k).duplicated}
    stamps = [s for _, s in out]
    assert len(stamps) == len(STAMPS) + len(dup)
    for k in STAMPS:
        assert stamps.count(k) == (2 if k in dup else 1)
    assert all(now == s for now, s in out)  # not queued: delivered on arrival


def test_no_fault_no_draw():
    inj = FaultInjector(FaultConfig(), 1)
    s = sample(1, 500)
    assert inj.offer(s) == [s] and inj.queue == [] and inj.counts == {"offered": 1}


def parser():
    p = argparse.ArgumentParser()
    cli_args.add_fault_arguments(p)
    return p


def test_to_argv_round_trips_through_the_cli():
    cfg = FaultConfig(loss=0.1, delay_s=0.3, seed=11, jitter_s=0.123456789, reorder=0.05, duplicate=1 / 3)
    assert cli_args.fault_config(parser().parse_args(cfg.to_argv())) == cfg
    assert cli_args.fault_config(parser().parse_args(FaultConfig().to_argv())) == FaultConfig()


@pytest.mark.parametrize("flag,value", [("--inject-jitter", "-0.1"), ("--inject-jitter", "nan"),
                                        ("--inject-reorder", "1.0"), ("--inject-reorder", "nan"),
                                        ("--inject-duplicate", "-1"), ("--inject-duplicate", "inf")])
def test_bad_fault_flags_are_one_line_errors(flag, value):
    with pytest.raises(UserError, match=flag):
        cli_args.fault_config(parser().parse_args([flag, value]))
