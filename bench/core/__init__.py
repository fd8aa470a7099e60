"""The shared vocabulary: what every room of tlcbench may import, and what imports nothing of tlcbench.

errors.py   the error tree (`TlcbenchError` and below), each class with the exit code the CLI gives it
record.py   the run folder's format: file names, the episode record (`EpisodeRecord`), statuses, error kinds
ids.py      identities: `json_digest`, `PolicyIdentity`, `TaskInfo`
vocab.py    the benchmark's words and defaults: levels, groups, init states, the no-op action
"""
