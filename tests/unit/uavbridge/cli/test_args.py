"""Bad command-line flags: one line ``uavbridge: error: ...`` naming the problem, exit 2,
no traceback, and nothing started or written (the working folder stays empty). And the
onboard controller's torch thread count (uavbridge.cli.args.make_onboard_controller)."""

from __future__ import annotations

import pytest

from uavbridge.cli import main
from uavbridge.config import Config


def _garbage(tmp_path):
    f = tmp_path / "garbage.bin"
    f.write_bytes(b"\x00\xffnot a policy\x13" * 10)
    return f


CASES = [
    # (argv, a word the message must contain)
    (["nosuch"], "nosuch"),
    (["--bogus"], "bogus"),
    (["eval", "--count", "-1", "--generate", "validation"], "count"),
    (["eval", "--count", "abc"], "count"),
    (["eval", "--seed", "x"], "seed"),
    (["eval", "-s", "several", "-c", "bogus"], "bogus"),
    (["eval", "--generate", "bogus"], "bogus"),
    (["eval", "--scenario", "{tmp}/missing.json"], "missing.json"),
    (["eval", "-s", "several", "-c", "apf", "--k-att", "nan"], "k-att"),
    (["eval", "-s", "several", "-c", "apf", "--k-rep", "inf"], "k-rep"),
    (["eval", "-s", "several", "-c", "apf", "--k-att", "-1"], "k-att"),
    (["eval", "-s", "several", "--policy", "{garbage}"], "garbage.bin"),
    (["eval", "-s", "several", "-c", "td3-apf", "--policy", "{garbage}"], "garbage.bin"),
    (["eval", "-s", "several", "--batch", "0"], "batch"),
    (["plot", "-s", "{tmp}/missing.json", "-o", "{tmp}/x.png"], "missing.json"),
    (["bench", "nosuch"], "nosuch"),
    (["bench", "models", "--bogus"], "bogus"),
    (["train", "--out", "{tmp}/run", "--steps", "-5"], "steps"),
    (["train", "--out", "{tmp}/run", "--envs", "0"], "envs"),
    (["train", "--out", "{tmp}/run", "--gamma", "2"], "gamma"),
    (["train", "--out", "{tmp}/run", "--layout", "bogus"], "bogus"),
    (["train", "--out", "{tmp}/run", "--lr", "nan"], "lr"),
    (["export", "--policy", "{garbage}", "--out", "{tmp}/exp"], "garbage.bin"),
    (["export", "--format", "bogus", "--out", "{tmp}/exp"], "bogus"),
    (["sitl", "-n", "0"], "vehicles"),
    (["sitl", "-n", "1000"], "vehicles"),
    (["sitl", "--speed", "0"], "speed"),
    (["sitl", "--speed", "nan"], "speed"),
    (["sitl", "--home", "1,2"], "home"),
    (["sitl", "--signing-key-file", "{tmp}/missing.key"], "signing"),
    (["sitl", "--api-port-base", "70000"], "port"),
    (["sitl", "--scenario", "{tmp}/missing.json"], "missing.json"),
    (["fly", "--sitl", "--speed", "-1"], "speed"),
    (["fly", "--sitl", "--speed", "nan"], "speed"),
    (["fly", "--sitl", "--inject-loss", "1.5"], "inject-loss"),
    (["fly", "--sitl", "--inject-loss", "nan"], "inject-loss"),
    (["fly", "--sitl", "--inject-delay", "-1"], "inject-delay"),
    (["fly", "--sitl", "--policy", "{tmp}/missing.pt"], "missing.pt"),
    (["fly", "--sitl", "--policy", "{garbage}"], "garbage.bin"),
    (["fly", "--sitl", "--zenoh-config", "{tmp}/missing.json5"], "zenoh-config"),
    (["fly", "--sitl", "--zenoh-config", "{garbage}"], "zenoh-config"),
    (["fly", "--sitl", "--swarm", "a/b"], "swarm"),
    (["fly", "--sitl", "--scenario", "{tmp}/missing.json"], "missing.json"),
    (["fly", "--sitl", "--autopilot", "inav"], "inav"),
    (["fly", "--sitl", "-c", "apf", "--k-att", "nan"], "k-att"),
    (["fly", "--sitl", "--bogus"], "bogus"),
    (["agent", "--id", "0", "--mavlink", "udpin:127.0.0.1:1"], "id"),
    (["agent", "--id", "99", "--mavlink", "udpin:127.0.0.1:1"], "id"),
    (["agent", "--id", "2", "--role", "leader", "--mavlink", "udpin:127.0.0.1:1"], "role"),
    (["agent", "--id", "2", "--mavlink", "tcp:somewhere"], "mavlink"),
    (["agent", "--id", "2", "--mavlink", "udpin:127.0.0.1:1", "--expected", "a,b"], "expected"),
    (["agent", "--id", "2"], "mavlink"),
]


@pytest.mark.parametrize("argv, word", CASES, ids=[" ".join(a) for a, _ in CASES])
def test_bad_flag_is_one_line_and_starts_nothing(argv, word, tmp_path, monkeypatch, capsys):
    work = tmp_path / "work"
    work.mkdir()
    garbage = _garbage(tmp_path)
    monkeypatch.chdir(work)
    argv = [a.format(tmp=tmp_path, garbage=garbage) for a in argv]
    code = main(argv)
    out, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("uavbridge: error: ")]
    assert code == 2, (code, err[-2000:])
    assert len(errors) == 1, err[-2000:]
    assert "Traceback" not in err
    assert word in errors[0], errors[0]
    assert list(work.iterdir()) == [], "a rejected command wrote files"


def test_onboard_policy_runs_on_one_torch_thread():
    """The fly/agent CLI loads a td3-apf policy for batch-1 onboard inference on one torch
    thread (torch's pool only adds tick-latency jitter there); other controllers leave torch alone."""
    import torch

    from uavbridge.cli import args as cc

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        cc.make_onboard_controller("apf", None, None, None, Config())
        assert torch.get_num_threads() == 2
        cc.make_onboard_controller("td3-apf", None, None, None, Config())
        assert torch.get_num_threads() == cc.ONBOARD_TORCH_THREADS == 1
    finally:
        torch.set_num_threads(before)
