"""The issue-14 reliability suite: long runs against a live ``equigq serve``, kept out of ``make test``.

``make fuzz``  -> :mod:`bench.reliability.fuzz` (schemathesis, JSON + msgpack) and
                  :mod:`bench.reliability.battery` (hand-made bad bodies);
``make soak``  -> :mod:`bench.reliability.soak` (session churn + RSS, slow-loris, kill -9 + restart
                  under SDK load, 20 robot clients).
Each module runs alone (``python -m bench.reliability.<name> --help``), prints progress, writes a
JSON summary (``--out``) and exits non-zero when its target is missed.
"""
