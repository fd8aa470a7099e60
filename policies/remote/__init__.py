"""Policies behind a server: a model evaluated over a wire, not loaded in this process (DESIGN.md, "Policies
behind a server").

Three things are kept apart: the wire (`openpi_wire`: openpi's msgpack array codec; `connection`: its lock-step
websocket), the observation profile (`profiles`: cameras, rotation, resize with padding, state, prompt key, actions
executed per chunk) and the policy that joins them (`openpi_policy.OpenPIPolicy`, registered as `openpi`)::

    tlcbench run --policy openpi --url ws://127.0.0.1:8000 --suite libero_object --episodes 2
"""

from tlcbench.policies.remote.connection import RemotePolicyError, ServerError, ServerUnreachableError
from tlcbench.policies.remote.openpi_policy import OpenPIPolicy, ServedModelChangedError
from tlcbench.policies.remote.profiles import PROFILES, ObservationProfile, ReplyError, resolve_profile

__all__ = [
    "PROFILES",
    "ObservationProfile",
    "OpenPIPolicy",
    "RemotePolicyError",
    "ReplyError",
    "ServedModelChangedError",
    "ServerError",
    "ServerUnreachableError",
    "resolve_profile",
]
