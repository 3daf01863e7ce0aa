"""plant_fmu."""
