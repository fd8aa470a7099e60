"""Policies behind a server: a model evaluated over a wire, not loaded in this process (docs/architecture.md,
"Where to add": a policy wire).

Three things are kept apart: the wire (`openpi_wire`: openpi's msgpack array codec; `connection`: its lock-step
websocket; `vlaeval_wire` and `vlaeval_link`: vla-eval's envelope, codec and HELLO), the observation profile
(`profiles`: cameras, rotation, resize with padding, state, prompt key, actions executed per chunk) and the policy
that joins them (`openpi_policy.OpenPIPolicy`, registered as `openpi`; `vlaeval_policy.VlaEvalPolicy`, `vla_eval`)::

    tlcbench run --policy openpi --url ws://127.0.0.1:8000 --suite libero_object --episodes 2
    tlcbench run --policy vla_eval --url ws://127.0.0.1:8000 --suite libero_object --episodes 2 --image-size 256
"""

from tlcbench.policies.remote.connection import RemotePolicyError, ServerError, ServerUnreachableError
from tlcbench.policies.remote.links import ServedModelChangedError
from tlcbench.policies.remote.openpi_policy import OpenPIPolicy
from tlcbench.policies.remote.profiles import PROFILES, ObservationProfile, ReplyError, resolve_profile
from tlcbench.policies.remote.vlaeval_link import WrongWireError
from tlcbench.policies.remote.vlaeval_policy import VlaEvalPolicy

__all__ = [
    "PROFILES",
    "ObservationProfile",
    "OpenPIPolicy",
    "RemotePolicyError",
    "ReplyError",
    "ServedModelChangedError",
    "ServerError",
    "ServerUnreachableError",
    "VlaEvalPolicy",
    "WrongWireError",
    "resolve_profile",
]
