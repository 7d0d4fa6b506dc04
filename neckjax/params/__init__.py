"""Parameter tables: reading the CSV tables and poses, importing an OpenSim .osim, cohort tables."""
