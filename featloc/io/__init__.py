"""Inputs and outputs: traces (CSV, NPZ, ROS bags), the scenario TOML, atomic writes."""
