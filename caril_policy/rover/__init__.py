"""The EarthRover (LeRobot's ``earthrover_mini_plus`` robot) in the driving world.

* :mod:`~caril_policy.rover.server`: the FrodoBots SDK's HTTP endpoints served by the world
  (``caril-rover-sim``, :mod:`~caril_policy.rover.cli`), backed by :mod:`~caril_policy.rover.rover_world`;
* :mod:`~caril_policy.rover.kinematics`: the rover's (linear, angular) command as the car's speed and steering;
* :mod:`~caril_policy.rover.score`: departures and completions of a run, from the server's log;
* :mod:`~caril_policy.rover.config_caril_expert` / :mod:`~caril_policy.rover.caril_expert`: the world's expert
  as a LeRobot teleoperator (``--teleop.type=caril_expert``), registered when LeRobot imports the plugin.
"""
