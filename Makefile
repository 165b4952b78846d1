# Everything a fresh machine needs: Python 3.11+ and make. `make demo`, `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo demo-live demo-hosts repeat-hosts demo-ros2 test test-quick bench-solver bench-ros2 bench-fleet bench-fleet-quick bench-fleet-avoid bench-chains bench-chatter profile-fleet soak venv clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

# Debian's chromium, for the test that screenshots the recording in Rerun's web viewer: installed
# where apt-get and root are there (CI); elsewhere that test says why it skips.
CHROMIUM_STAMP := $(VENV)/.chromium
$(CHROMIUM_STAMP): $(STAMP)
	@command -v chromium >/dev/null || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null 2>&1 || \
	  { apt-get update -q >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null 2>&1; }; } || \
	  echo "chromium not installed: the web-viewer screenshot test will skip"
	touch $(CHROMIUM_STAMP)

# iproute2's `ip`, for the tests on simulated hosts (network namespaces): installed where root
# and apt-get are there; elsewhere those tests say why they skip.
IPROUTE_STAMP := $(VENV)/.iproute2
$(IPROUTE_STAMP): $(STAMP)
	@command -v ip >/dev/null || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && \
	  { DEBIAN_FRONTEND=noninteractive apt-get install -y -q iproute2 >/dev/null 2>&1 || \
	    { apt-get update -q >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q iproute2 >/dev/null 2>&1; }; }; } || \
	  echo "iproute2 not installed: the tests on simulated hosts will skip"
	touch $(IPROUTE_STAMP)

# ROS 2 Kilted's rclpy and messages (the project's extra `ros2`, ~260 MB of PyPI wheels), for the
# ROS 2 robots; where they cannot be installed the ROS 2 tests say why they skip.
ROS2_STAMP := $(VENV)/.ros2
$(ROS2_STAMP): $(STAMP)
	@$(PY) -m pip install --quiet -e '.[ros2]' >/dev/null 2>&1 || \
	  echo "ROS 2 wheels (ros-kilted-*) not installed: the ROS 2 tests will skip"
	touch $(ROS2_STAMP)

# ROS 2 traffic of the demo and the tests stays on this machine, in a domain of its own
ROS2_ENV := ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=$${ROS_DOMAIN_ID:-42}

# The paper's chain as separate processes over Zenoh, its recording checked, and its commands
# compared bit for bit with the single-process reference run.
demo: $(STAMP)
	$(VENV)/bin/fleet run launch/scenarios/paper-c-chain5.toml --run-dir runs/demo
	$(VENV)/bin/rerun rrd verify runs/demo/run.rrd
	$(VENV)/bin/fleet run launch/scenarios/paper-c-chain5.toml --in-process --quiet --summary runs/demo/reference.json > /dev/null
	$(VENV)/bin/fleet compare runs/demo/summary.json runs/demo/reference.json
	$(VENV)/bin/fleet figures runs/demo
	@echo "open the recording with: $(VENV)/bin/rerun runs/demo/run.rrd"

# Live operations, walked through in real time (about 95 s): the chain with a spare, served live
# (`fleet view runs/demo-live` from another terminal), `fleet ctl` status and a reshape to a wedge,
# a robot killed and the spare taking its slot, the robot started again as the spare.
demo-live: $(STAMP)
	$(PY) -m launch.local.demo_live runs/demo-live

# The same chain over three simulated hosts (network namespaces A, B, C; needs root and
# iproute2): where each robot ran, the cross-host latency, and the bit-for-bit comparison.
demo-hosts: $(STAMP) $(IPROUTE_STAMP)
	$(PY) -m launch.hosts.simulated --run-dir runs/demo-hosts
	$(VENV)/bin/fleet run launch/scenarios/paper-c-chain5.toml --in-process --quiet --summary runs/demo-hosts/reference.json > /dev/null
	$(VENV)/bin/fleet compare runs/demo-hosts/summary.json runs/demo-hosts/reference.json
	$(PY) -m launch.hosts.simulated --run-dir runs/demo-hosts-realtime --mode realtime

# make demo-hosts TIMES times in a row (default 20): a good run over hosts must never fail, at teardown or before
repeat-hosts: $(STAMP) $(IPROUTE_STAMP)
	$(PY) -m bench.repeat_hosts --times $${TIMES:-20}

# Five TurtleBot-class robots through the ROS 2 bridge, against five simulated ROS 2 robots
# (fleet ros2-sim), in real time: the recording, the summary, the figures.
demo-ros2: $(ROS2_STAMP)
	$(ROS2_ENV) $(VENV)/bin/fleet run turtlebot-chain5 --ros2-sim --run-dir runs/demo-ros2
	$(VENV)/bin/rerun rrd verify runs/demo-ros2/run.rrd
	$(VENV)/bin/fleet figures runs/demo-ros2
	@echo "open the recording with: $(VENV)/bin/rerun runs/demo-ros2/run.rrd"

# Everything: tests/unit, tests/fleet (processes over loopback), tests/hosts (network namespaces),
# tests/ros2 (the bridge with real ROS 2 nodes).
test: $(STAMP) $(CHROMIUM_STAMP) $(IPROUTE_STAMP) $(ROS2_STAMP)
	$(PY) -m pytest -q

# The edit loop: tests/unit alone (maths, controllers, scenarios, messages, in-process runs; no
# process is started there).
test-quick: $(STAMP)
	$(PY) -m pytest -q -m "not fleet"

bench-solver: $(STAMP)
	$(PY) -m bench.bench_solver

bench-fleet: $(STAMP)
	$(PY) -m bench.bench_fleet

bench-fleet-quick: $(STAMP)
	$(PY) -m bench.bench_fleet --quick

# the ROS 2 bridge: forwarding and delivery latency, CPU per robot-step against the simulated world, 20 robots at 10 Hz
bench-ros2: $(ROS2_STAMP)
	$(PY) -m bench.bench_ros2 $(ARGS)

# 20 robots with collision avoidance on (sensing range 45: each robot has 2-4 neighbours in range)
bench-fleet-avoid: $(STAMP)
	$(PY) -m bench.bench_fleet --sizes 20 --avoid 45 --out runs/bench-fleet-avoid.json

# long chains in one process (20 and 64 robots) and the demo chain's inputs: chatter, errors down the chain
bench-chains: $(STAMP)
	$(PY) -m bench.bench_chains $(ARGS)

# where the chatter comes from: the terminal laws re-evaluated unsaturated, their w split into terms (runs/chatter.png)
bench-chatter: $(STAMP)
	$(PY) -m bench.chatter $(ARGS)

# where a robot-step's CPU goes (py-spy and /proc); ARGS="--robots 64 --mode realtime"
profile-fleet: $(STAMP)
	$(PY) -m bench.profile_fleet $(ARGS)

# 32 robots in real time for 10 minutes: late commands and memory growth (not part of make test)
soak: $(STAMP)
	$(PY) -m bench.soak $(ARGS)

clean:
	rm -rf $(VENV) runs .pytest_cache
