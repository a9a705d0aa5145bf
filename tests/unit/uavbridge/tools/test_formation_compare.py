import pytest

from uavbridge.config import DEFAULT
from uavbridge.tools.formation_compare import _config


def test_settings_reach_their_config_and_bad_ones_are_one_line_errors():
    cfg = _config(DEFAULT, ["pace_min=1.0", "trail=False", "safety.follower_fence_trail=False"])
    assert cfg.consensus.pace_min == 1.0 and cfg.consensus.trail is False
    assert cfg.safety.follower_fence_trail is False and DEFAULT.safety.follower_fence_trail is True
    for bad, why in (("pace_min", "not FIELD=VALUE"), ("no_such=1", "no field 'no_such'"),
                     ("safety.nope=1", "SafetyConfig has no field 'nope'"), ("pace_min=fast", "not a Python literal")):
        with pytest.raises(SystemExit) as e:
            _config(DEFAULT, [bad])
        assert why in str(e.value) and "\n" not in str(e.value)
