"""LeRobot's plugin module for TLC-DiT: LeRobot imports it at start-up, which registers the `tlc_dit` type.

With it installed (`make setup` does), no discover flag is needed::

    lerobot-train --policy.type=tlc_dit --dataset.repo_id=... --output_dir=...
    lerobot-eval --policy.path=<a tlc_dit checkpoint> --env.type=tlcbench --env.suite=libero_spatial ...

The policy itself is `tlcbench.policies.tlc_dit` (configuration, modeling and processor modules).
"""

from tlcbench.policies.tlc_dit import TLCDiTConfig, TLCDiTPolicy, make_tlc_dit_pre_post_processors

__all__ = ["TLCDiTConfig", "TLCDiTPolicy", "make_tlc_dit_pre_post_processors"]
