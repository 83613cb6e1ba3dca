"""Composition root: the programs behind `hil` subcommands (the only hil modules that import controller/ or plant_fmu/)."""
