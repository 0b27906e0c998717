"""The Parquet cache: the contract between offline prep (``pipelines``) and training (``tacocc``).

``schema`` says what a row holds, ``codec`` turns arrays into the bytes stored in it and back,
``shards`` writes a shard atomically with its sidecar and verifies it, ``manifest`` merges the sidecars,
and ``dataset`` is a torch ``Dataset`` that reads one row group at a time.
"""
