"""The throttle ECU: sensing, controllers, estimators, fuzzy tuner and the node loop.

Depends on ``dbc`` only; everything it knows of the plant arrives as CAN frames, and its model
of the throttle body (for the model-based controllers) comes from its calibration file.
"""
