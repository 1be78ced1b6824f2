"""The agent process: rounds with the neighbours, deadlines, fault injection, options."""
