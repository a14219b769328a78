"""Analysis tools (command-line entry points); they may use the true dynamics, the planner never does."""
