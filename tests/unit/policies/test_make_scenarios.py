import json
from pathlib import Path

import numpy as np

from uavbridge.scenario import resolve

from policies import make_scenarios as ms

ROOT = Path(ms.__file__).parent / "scenarios"


def test_committed_sets_load_and_are_big_enough():
    lm = resolve(str(ROOT / "local-minima"))
    dyn = resolve(str(ROOT / "dynamic"))
    assert len(lm) >= 30 and len(dyn) >= 30
    assert {n.name.split("-")[1] for n in lm} == set(ms.KINDS)
    movers = [o for sc in dyn for o in sc.obstacles if any(o.velocity_m_s)]
    assert len(movers) >= 3 * len(dyn)
    assert all(abs(np.hypot(*o.velocity_m_s) - 5.0) < 1e-9 for o in movers)


def _rounded(x):
    """JSON value with every float rounded to 12 significant digits."""
    if isinstance(x, float):
        return float(f"{x:.12g}")
    if isinstance(x, list):
        return [_rounded(v) for v in x]
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    return x


def test_committed_sets_are_what_the_generator_writes(tmp_path):
    ms.main(["--out", str(tmp_path)])
    for sub in ("local-minima", "dynamic"):
        a = sorted(p.name for p in (ROOT / sub).glob("*.json"))
        b = sorted(p.name for p in (tmp_path / sub).glob("*.json"))
        assert a == b
        for name in a:
            # the same scenarios; numbers to 1e-12 (numpy's trigonometry may differ in the
            # last bit between releases: a committed 281.52030684152237 regenerates as
            # 281.5203068415223 with numpy 2.4)
            got = json.loads((tmp_path / sub / name).read_text())
            want = json.loads((ROOT / sub / name).read_text())
            assert _rounded(got) == _rounded(want), name


def test_training_seeds_differ_from_committed():
    committed = {sc.goal_m for sc in resolve(str(ROOT / "local-minima"))}
    train = {sc.goal_m for sc in ms.local_minima(40, 100)}
    assert not committed & train


def test_local_minima_trap_plain_apf(cfg):
    """The committed local-minimum set really traps plain APF (< 20 % success)."""
    from uavbridge.leader import ApfController
    from uavbridge.evaluation import evaluate
    s = evaluate(resolve(str(ROOT / "local-minima")), ApfController(cfg, cfg.apf.k_att_default, cfg.apf.k_rep_default), cfg)
    assert s["success"] < 0.2
