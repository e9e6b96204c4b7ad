"""The runtime wiring: Zenoh sessions, the role node, the real-time ticker, liveness, telemetry
publishing, results over Zenoh, --repeat services. Imports the core, never the views or commands."""
