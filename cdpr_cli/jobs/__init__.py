"""Jobs: one function per command, ``run(config) -> Result``; no click below this line."""
