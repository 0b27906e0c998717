"""tacocc-eval: occupancy metrics (SurroundOcc's semantics) and the paper's tables from prediction files.

``labels`` (ground truth sources) and ``tacocc.predictions`` (the prediction files) feed ``evaluate``,
which streams over the samples into ``metrics`` / ``ranges`` / ``kfreq`` / ``efficiency`` accumulators;
``tables`` turns the results into the paper's tables, ``render`` writes them, ``figures`` draws them,
``cli`` is the ``tacocc-eval`` command. Imports ``tacocc``, never ``pipelines``.
"""
