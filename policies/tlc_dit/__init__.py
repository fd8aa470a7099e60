"""TLC-DiT as a LeRobot policy package (type `tlc_dit`).

Importing it registers the config with LeRobot. The plugin distribution `lerobot_policy_tlc_dit` (plugins/, installed
by `make setup`) imports it whenever LeRobot's own tools start, so they find the policy with no discover flag::

    lerobot-train --policy.type=tlc_dit ...
"""

from tlcbench.policies.tlc_dit.configuration_tlc_dit import ABLATIONS, TLCDiTConfig
from tlcbench.policies.tlc_dit.modeling_tlc_dit import TLCDiTPolicy
from tlcbench.policies.tlc_dit.processor_tlc_dit import make_tlc_dit_pre_post_processors

__all__ = ["ABLATIONS", "TLCDiTConfig", "TLCDiTPolicy", "make_tlc_dit_pre_post_processors"]
