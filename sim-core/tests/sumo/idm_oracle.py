"""SUMO oracle for sim-core's IDM step (spec section 2).

Runs a two-vehicle leader/follower scenario on one straight lane through
libsumo and prints one CSV row per simulation step:

    step,leader_pos,leader_speed,follower_pos,follower_speed,follower_accel

Positions are SUMO lane positions of the front bumper, in metres. The leader
is driven with setSpeed (speedMode 0); the follower is SUMO's own IDM with the
parameters of spec section 2. Usage: idm_oracle.py CASE, CASE in {1, 2}.
"""

import os
import subprocess
import sys
import tempfile

import sumo  # eclipse-sumo: gives SUMO_HOME and the binaries
import libsumo as traci

V_LIMIT = 29.06
DT = 0.1


def leader_speed(case: int, t: float) -> float:
    """Leader's commanded speed at time t (s)."""
    brake_start = 2.0
    if case == 1:  # 3 m/s^2 from 29 to 15 m/s
        return max(15.0, 29.0 - 3.0 * max(0.0, t - brake_start))
    if case == 2:  # 8 m/s^2 from 29 down to 0
        return max(0.0, 29.0 - 8.0 * max(0.0, t - brake_start))
    raise SystemExit(f"unknown case {case}")


def write(path: str, text: str) -> None:
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)


def main() -> None:
    case = int(sys.argv[1])
    steps = int(sys.argv[2]) if len(sys.argv) > 2 else 300
    work = tempfile.mkdtemp(prefix="idm-oracle-")
    write(os.path.join(work, "n.nod.xml"),
          '<nodes><node id="a" x="0" y="0"/><node id="b" x="3000" y="0"/></nodes>')
    write(os.path.join(work, "e.edg.xml"),
          f'<edges><edge id="ab" from="a" to="b" numLanes="1" speed="{V_LIMIT}"/></edges>')
    netconvert = os.path.join(sumo.SUMO_HOME, "bin", "netconvert")
    subprocess.run([netconvert, "-n", "n.nod.xml", "-e", "e.edg.xml", "-o", "net.xml",
                    "--no-turnarounds", "true"], cwd=work, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    write(os.path.join(work, "r.rou.xml"), f"""<routes>
  <vType id="lead" accel="2.6" decel="9" emergencyDecel="10" length="5" minGap="2.5"
         speedFactor="1" speedDev="0" maxSpeed="50"/>
  <vType id="idm" carFollowModel="IDM" accel="2.6" decel="4.5" emergencyDecel="9"
         tau="1" minGap="2.5" length="5" speedFactor="1" speedDev="0" maxSpeed="50"/>
  <route id="r" edges="ab"/>
  <vehicle id="leader" type="lead" route="r" depart="0" departPos="140" departSpeed="29"
           insertionChecks="none"/>
  <vehicle id="follower" type="idm" route="r" depart="0" departPos="100" departSpeed="29"
           insertionChecks="none"/>
</routes>""")
    traci.start(["sumo", "-n", os.path.join(work, "net.xml"), "-r", os.path.join(work, "r.rou.xml"),
                 "--step-length", str(DT), "--no-step-log", "true", "--no-warnings", "true",
                 "--collision.action", "none"])
    traci.simulationStep()  # inserts both vehicles
    traci.vehicle.setSpeedMode("leader", 0)
    print("step,leader_pos,leader_speed,follower_pos,follower_speed,follower_accel")
    for k in range(steps):
        t = traci.simulation.getTime()
        print(f"{k},{traci.vehicle.getLanePosition('leader')!r},{traci.vehicle.getSpeed('leader')!r},"
              f"{traci.vehicle.getLanePosition('follower')!r},{traci.vehicle.getSpeed('follower')!r},"
              f"{traci.vehicle.getAcceleration('follower')!r}")
        traci.vehicle.setSpeed("leader", leader_speed(case, t))
        traci.simulationStep()
    traci.close()


if __name__ == "__main__":
    main()
