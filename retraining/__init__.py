"""The retraining application: cycles of new data, challengers, the gate and promotion.

It sits on top of the trainer (training/), the ETL (pipelines/) and the server's predictor
(serving/); nothing below imports it. ``drivecast retrain``, ``schedule`` and ``runs`` are its
verbs (retraining/cli.py).
"""
