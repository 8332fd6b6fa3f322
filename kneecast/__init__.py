"""kneecast: real-time knee-joint-angle forecasting for wearable robotics.

The distribution's import names all live under `kneecast`: the top-level folders of the repository are
mapped onto subpackages by pyproject.toml's package-dir (`gait/` is `kneecast.gait`, `service/` is
`kneecast.service`, ...), so nothing generic like `service` or `training` lands in a user's environment.
"""
