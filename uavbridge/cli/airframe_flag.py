"""``--airframe`` of the commands that fly (sitl, fly, eval, plot), defined once; a light
module so that ``uavbridge sitl`` does not import what only the agents need."""

from __future__ import annotations

import argparse
from dataclasses import replace

from uavbridge.config import AIRFRAMES, UNICYCLE, Config


def add_airframe_argument(p: argparse.ArgumentParser) -> None:
    """``--airframe unicycle|multicopter`` (:mod:`uavbridge.models.airframe`)."""
    p.add_argument("--airframe", choices=AIRFRAMES, default=UNICYCLE,
                   help="vehicle model of the simulated flight stack: unicycle = the paper's kinematics (eqs 3-9, "
                        "what the policy was trained on; the default), multicopter = holonomic, velocity tracked "
                        "with acceleration/jerk limits, yaw independent of it")


def config_with_airframe(cfg: Config, airframe: str) -> Config:
    """``cfg`` whose vehicle side flies ``airframe``; its perception hands the obstacle-motion
    estimate the range profile's local minima (``SensorConfig.motion_points``: a multicopter's
    filter reads every sector with them, the followers' law of both airframes the movers among
    them, ``ConsensusConfig.hidden_movers``)."""
    if cfg.kin.airframe == airframe and cfg.sensor.motion_points == "local_minima":
        return cfg
    return replace(cfg, kin=replace(cfg.kin, airframe=airframe), sensor=replace(cfg.sensor, motion_points="local_minima"))
