"""Policies that turn latent plans into actions: the inverse dynamics model (CompACT Sec. F)
and the DDPM it samples actions with."""

from wmplan.policies import ddpm
from wmplan.policies.idm import IDMConfig, InverseDynamics, preset

__all__ = ["IDMConfig", "InverseDynamics", "ddpm", "preset"]
