"""Model implementations; reach them through `training.zoo`, which keeps one interface for all."""
