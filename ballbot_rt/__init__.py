"""ballbot_rt — planner, real-time controller and CAN plant simulator of a ballbot.

After Nagarajan, Kantor & Hollis, "Trajectory Planning and Control of an Underactuated
Dynamically Stable Single Spherical Wheeled Mobile Robot", ICRA 2009.

Layering (imports only go downwards):

    cli      → runtime, sim, planner
    runtime  → control, protocol, planner.planfile, config
    sim      → model, protocol, config
    planner  → model, config
    control  → model (gain design only)
    protocol → config
    model, config, errors  (pure, no I/O besides config loading)
"""

__version__ = "0.1.0"
