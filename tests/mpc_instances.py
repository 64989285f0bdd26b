"""Realistic follower-MPC instances shared by the MPC tests (the generator lives in the
benchmark module so that ``python -m cosim.bench.mpc`` can generate the same set)."""

from cosim.bench.mpc import Case, apply_case, build_mld, generate_instances, random_case

__all__ = ["Case", "random_case", "apply_case", "build_mld", "generate_instances"]
