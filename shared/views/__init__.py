"""The views: the monitor node (the only Rerun-importing process), the Rerun blueprint and logging,
the viewers, the figures. Imports the core and the runtime, never the commands."""
