"""The env families and what qfleet makes of an env: any Gymnasium id with
Discrete actions and vector, image or Discrete observations. More: docs/modules.md.

One module per family (family.py: what a family says, and which one an id
is); make.py: the vector env, eval copies, caps and spaces, whatever the
family. The built-in families register here, the default first."""

from common.envs.atari import AtariFamily
from common.envs.family import EnvError, EnvFamily, families, family_of, install, register_family
from common.envs.make import (
    EnvInfo,
    env_seed,
    eval_step_cap,
    inspect_env,
    make_copies,
    make_one,
    make_vec,
    obs_spec_for,
    reset_copies,
)
from common.envs.minatar import MinAtarFamily
from common.envs.qfleet import QFLEET_ENVS, REMOTE_CARTPOLE, QfleetFamily, exact_model, register_qfleet_envs
from common.envs.registry import GymnasiumFamily, registered_id

register_family(GymnasiumFamily())  # the default: it owns every id, and is asked last
register_family(QfleetFamily())
register_family(MinAtarFamily())
register_family(AtariFamily())

__all__ = [
    "QFLEET_ENVS",
    "REMOTE_CARTPOLE",
    "EnvError",
    "EnvFamily",
    "EnvInfo",
    "GymnasiumFamily",
    "env_seed",
    "eval_step_cap",
    "exact_model",
    "families",
    "family_of",
    "inspect_env",
    "install",
    "make_copies",
    "make_one",
    "make_vec",
    "obs_spec_for",
    "register_family",
    "register_qfleet_envs",
    "registered_id",
    "reset_copies",
]
