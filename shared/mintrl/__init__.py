"""mintrl: distributed multi-task SAC with Mint (matrix-interleaving) networks.

Importing the top-level package is cheap and never imports torch: actors and the evaluator
depend only on numpy, msgpack and zenoh. Torch lives in ``mintrl.nn``, ``mintrl.sac`` and
``mintrl.checkpoint``.
"""

__version__ = "0.1.0"
