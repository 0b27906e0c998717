"""Losses for semantic occupancy: Lovász-softmax, class-weighted cross-entropy, MonoScene's SCAL terms,
and the paper's ``L_occ`` (``occupancy``). One loss per module; import from the module."""
