"""Co-simulation with SUMO: the bridge (the only code that touches libsumo/TraCI), traffic
demand and events, following and overtaking tactics, footprint interaction, the loop that
runs a scenario, taking over a vehicle in a user's loop, and metrics from a trace."""
