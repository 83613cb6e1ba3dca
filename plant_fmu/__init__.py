"""plant_fmu package."""
