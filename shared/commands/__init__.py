"""The commands on top: `teleop run` (orchestrate), `teleop sim` (offline), `teleop summarize`
(summary), `teleop bench`, `teleop tune`. May import everything below."""
