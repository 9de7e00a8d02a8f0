"""The project's memory-dependent ``GM-`` tasks, one file per task; importing registers them."""
