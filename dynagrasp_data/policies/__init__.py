"""Base policies: the frozen policies DynaWM sits on, and the evaluation-only sanity checks, in one registry.

=========================  ===============================================================  ======================
``--vla``                  what emits the chunk                                             module
=========================  ===============================================================  ======================
smolvla, xvla, pi0, pi05,  a frozen lerobot checkpoint per ``fine`` / ``coarse``            :mod:`.lerobot`
act, diffusion
perceived                  a perception net (views -> target and basket positions) in      :mod:`.perceived`
                           front of a Diffusion policy on the task state, both learned
reactive                   privileged diagnostic: the target's current position (coarse:    :mod:`.reactive`
                           1 cm observation noise)
expert                     the scripted expert's next H actions (evaluation only)           :mod:`.expert`
random                     uniform random actions (evaluation only)                         :mod:`.uniform`
=========================  ===============================================================  ======================

:mod:`.base` holds the protocol (:class:`BasePolicy`: what caching and evaluation call), the registry
(:data:`POLICIES` of :class:`PolicySpec`), :func:`resolve_policy` (name + checkpoint kind -> a picklable
:class:`PolicyRef` that any process builds) and the checkpoint helpers. A new policy is one module defining its class
and registering its spec; importing this package registers the built-in ones.
"""

# isort: off
# importing the policy modules registers the built-in policies, in this order (the CLI's and the reports' order)
from dynagrasp_data.policies import lerobot, perceived, reactive, expert, uniform  # noqa: F401
# isort: on
from dynagrasp_data.policies.base import (
    CHECKPOINT_KINDS,
    DEFAULT_CHECKPOINT_ROOT,
    POLICIES,
    BasePolicy,
    ChunkShapeError,
    DamagedCheckpointError,
    MissingCheckpointError,
    PolicyRef,
    PolicySpec,
    cacheable_spec,
    check_chunk,
    check_ckpt_kind,
    check_policy_path,
    checkpoint_dir,
    checkpoint_hash,
    chunk_many,
    fork_policy,
    frame_offsets,
    policy_help,
    reads_history,
    resolve_policy,
    resolve_policy_path,
    short_hash,
    verified_hash,
)

__all__ = [
    "CHECKPOINT_KINDS",
    "DEFAULT_CHECKPOINT_ROOT",
    "POLICIES",
    "BasePolicy",
    "ChunkShapeError",
    "DamagedCheckpointError",
    "MissingCheckpointError",
    "PolicyRef",
    "PolicySpec",
    "cacheable_spec",
    "check_chunk",
    "check_ckpt_kind",
    "check_policy_path",
    "checkpoint_dir",
    "checkpoint_hash",
    "chunk_many",
    "fork_policy",
    "frame_offsets",
    "policy_help",
    "reads_history",
    "resolve_policy",
    "resolve_policy_path",
    "short_hash",
    "verified_hash",
]
