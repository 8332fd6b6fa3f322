"""Gait data: the sensor channel schema, recording loaders, the synthetic generator, windowing.

numpy only: this package is shared by training, export and the service.
"""
