"""Stage-A Cerebrum feature cache (paper §Feature Caching, Appendix "Cache Schema").

The frozen Cerebrum runs offline once over a LeRobotDataset at the cadence the policy uses online; the Pons and
Cerebellum then train on the cached multi-layer features inside ordinary `lerobot-train` (Stage B,
``--policy.cerebrum_cache=<dir>``), so training never loads the VLM.

Modules: `identity` (what the features depend on, and its version hash), `store` (the on-disk format, atomic
writes, look-ups, shard merge), `build` (Stage A), `validate` (integrity checks), `view` (PNG of samples).
"""

from lerobot_saivla.cache.identity import cache_identity, identity_differences, version_hash

__all__ = ["cache_identity", "identity_differences", "version_hash"]
