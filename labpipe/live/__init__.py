"""Closed loop: live forecasting on a pose stream, trigger rules and the serial link to a stimulus controller."""
