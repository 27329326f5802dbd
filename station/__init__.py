"""The simulated work cell: UR5e + Robotiq 2F-85 + D435i-like camera + clutter on a table, as one Drake diagram.

    from station import load_scenario, make_station
    station = make_station(load_scenario("demo"))
"""

from station.scenario import Scenario, load_scenario
from station.station import make_station, make_station_with_parts

__all__ = ["Scenario", "load_scenario", "make_station", "make_station_with_parts"]
