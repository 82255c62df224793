"""The throttle body and pedal: dynamics, sensors and noise, scenarios, and the node loop.

Depends on ``dbc`` only; everything it knows of the ECU arrives as CAN frames.
"""
