"""The chapter-3 loop's config as the pure simulation's parameter objects.

Light (numpy and :mod:`pipeline.sim` only): the config validation of the stages built on
the loop (``planner``) evaluates the bounds through these, and must not import pandas.
"""

from __future__ import annotations

import numpy as np

from pipeline.sim import bounds_ch3 as bnd
from pipeline.sim import nonholonomic as nh
from pipeline.stages.nonholonomic.schema import SwitchedLoopConfig


def controller_params(cfg: SwitchedLoopConfig) -> nh.ControllerParams:
    c, d = cfg.controller, cfg.disturbance
    return nh.ControllerParams(
        k_s=c.k_s,
        k_n2=c.k_n2,
        k1_hat=c.k1_hat,
        k2_hat=c.k2_hat,
        alpha0=c.alpha0,
        alpha1=c.alpha1,
        eps1=c.eps1,
        alpha2=c.alpha2,
        alpha3=c.alpha3,
        eps2=c.eps2,
        dbar3=d.dbar[2],
        dbar4=d.dbar4,
    )


def bound_params(cfg: SwitchedLoopConfig) -> bnd.BoundParams:
    c, b = cfg.controller, cfg.bounds
    return bnd.BoundParams(
        k_s=c.k_s,
        k_n2=c.k_n2,
        k1_hat=c.k1_hat,
        k2_hat=c.k2_hat,
        alpha0=c.alpha0,
        eps1=c.eps1,
        alpha2=c.alpha2,
        eps2=c.eps2,
        dbar=float(np.linalg.norm(cfg.disturbance.dbar)),
        c=b.c,
        e_M=b.e_M,
        e_T=b.e_T,
    )


def plant(cfg: SwitchedLoopConfig) -> nh.Plant:
    p = cfg.projection
    box = nh.ProjectionBox(lo=np.asarray(p.lo, float), hi=np.asarray(p.hi, float), layer=p.layer)
    return nh.Plant(centers=np.asarray(cfg.landmarks, float), radius=cfg.region_radius, box=box)
