"""The step nodes' lockstep joining rule without ROS (docs/ARCHITECTURE.md §3): StepJoiner."""

import subprocess
import sys

import pytest

from blind_planner.cores.lockstep import RepeatCache, StampBuffer, StepJoiner, tick_stamp_problem

P = 50_000_000  # period, ns


def tick(stamp: int, observed: bool = True, **fields) -> dict:
    return {"stamp_ns": stamp, "observed": observed, **fields}


def run(joiner: StepJoiner, outputs=lambda step: [f"out{step.stamp}"]) -> list:
    """Process every ready step, as a node's _advance does; returns the steps."""
    steps = []
    for step in joiner.ready():
        steps.append(step)
        joiner.finish(step, outputs(step))
    return steps


def planner_joiner(**kw) -> StepJoiner:
    return StepJoiner(P, ("identification",), documents={"abstraction": ("identification", "abstraction_version")},
                      **kw)


def controller_joiner() -> StepJoiner:
    return StepJoiner(P, ("identification", "planner"), observed_from="identification",
                      documents={"abstraction": ("identification", "abstraction_version"),
                                 "policy": ("planner", "policy_version")})


def test_out_of_order_arrival_is_processed_in_stamp_order():
    j = StepJoiner(P, ("gate",))
    assert j.add_pose(P, "x1") and j.add_tick("gate", P, tick(P))   # step 1 before step 0
    assert run(j) == []                                             # step 0 is not in: nothing yet
    assert j.add_tick("gate", 0, tick(0))
    assert run(j) == []                                             # tick 0 observed, pose 0 still in flight
    assert j.add_pose(0, "x0")
    steps = run(j)
    assert [(s.stamp, s.pose) for s in steps] == [(0, "x0"), (P, "x1")]
    assert j.next_stamp == 2 * P


def test_pose_missing_for_an_observed_tick_blocks_until_it_arrives():
    j = planner_joiner()
    j.add_tick("identification", 0, tick(0, abstraction_version=0))
    j.add_tick("identification", P, tick(P, False, abstraction_version=0))
    assert run(j) == [] and j.next_stamp == 0
    j.add_pose(0, "x0")
    assert [s.stamp for s in run(j)] == [0, P]


def test_blind_tick_proceeds_without_pose_and_ignores_a_stray_one():
    j = StepJoiner(P, ("gate",))
    j.add_tick("gate", 0, tick(0, observed=False))
    (step,) = run(j)
    assert step.stamp == 0 and step.observed is False and step.pose is None
    j.add_pose(P, "x1")                           # a pose for a step whose tick says blind is not used
    j.add_tick("gate", P, tick(P, observed=False))
    (step,) = run(j)
    assert step.observed is False and step.pose is None


def test_unknown_version_blocks_until_the_document_arrives():
    j = controller_joiner()
    j.add_tick("identification", 0, tick(0, False, abstraction_version=0, excitation_u=None))
    j.add_tick("planner", 0, {"stamp_ns": 0, "policy_version": 0})
    (step,) = run(j)                                                  # version 0: nothing to wait for
    assert step.documents == {"abstraction": None, "policy": None}
    j.add_tick("identification", P, tick(P, False, abstraction_version=1, excitation_u=None))
    assert run(j) == []                                               # the planner tick is missing too
    j.add_tick("planner", P, {"stamp_ns": P, "policy_version": 2})
    assert run(j) == []                                               # neither version known
    j.add_document("abstraction", 1, "A1")
    assert run(j) == []                                               # policy 2 still unknown
    j.add_document("policy", 1, "P1")
    assert run(j) == []                                               # a different version does not do
    j.add_document("policy", 2, "P2")
    (step,) = run(j)
    assert step.versions == {"abstraction": 1, "policy": 2}
    assert step.documents == {"abstraction": "A1", "policy": "P2"}
    assert step.ticks["identification"]["abstraction_version"] == 1 and step.ticks["planner"]["policy_version"] == 2


def test_repeated_stamp_is_answered_from_the_cache():
    j = planner_joiner()
    j.add_tick("identification", 0, tick(0, False, abstraction_version=0))
    run(j, lambda step: ["tick0"])
    assert j.is_processed(0) and not j.is_processed(P)
    assert j.add_tick("identification", 0, tick(0, True, abstraction_version=5)) is False   # a resend
    assert j.repeated(0) == ["tick0"]
    assert j.repeated(P) == []                      # not processed: nothing cached
    assert run(j) == []                             # the repeat was not buffered as a new step
    assert j.buffered()["identification"] == []


def test_repeat_cache_forgets_old_steps():
    j = StepJoiner(P, ("gate",), repeat_size=3)
    for k in range(5):
        j.add_tick("gate", k * P, tick(k * P, observed=False))
    run(j)
    assert [j.repeated(k * P) for k in range(5)] == [[], [], ["out100000000"], ["out150000000"], ["out200000000"]]
    cache = RepeatCache(2)
    for k in range(3):
        cache.put(k, [k])
    assert cache.get(0) is None and cache.get(2) == [2]


def test_pruning_forgets_processed_stamps_and_late_inputs():
    j = StepJoiner(P, ("gate",), previous_input=True)
    for k in range(3):
        j.add_input(k * P, f"u{k}")
    j.add_tick("gate", 0, tick(0, observed=False))
    j.add_tick("gate", P, tick(P, observed=False))
    j.add_tick("gate", 3 * P, tick(3 * P, observed=False))
    j.add_pose(3 * P, "x3")
    assert [s.stamp for s in run(j)] == [0, P]
    buf = j.buffered()
    assert buf["gate"] == [3 * P] and buf["pose"] == [3 * P]
    assert buf["previous"] == [0, P, 2 * P]         # step 2 reads u1; u0 kept as the fallback before it
    assert j.add_pose(0, "late") is False and j.add_tick("gate", P, tick(P)) is False
    assert j.buffered()["pose"] == [3 * P]
    j.add_tick("gate", 2 * P, tick(2 * P, observed=False))
    assert [(s.stamp, s.previous) for s in run(j)] == [(2 * P, "u1"), (3 * P, "u2")]
    assert j.buffered() == {"gate": [], "pose": [], "previous": [2 * P]}   # step 4 falls back on u2 at most


def test_previous_input_is_waited_for_in_lockstep_and_falls_back_otherwise():
    lock = StepJoiner(P, ("gate",), previous_input=True, wait_for_previous=True)
    free = StepJoiner(P, ("gate",), previous_input=True, wait_for_previous=False)
    for j in (lock, free):
        j.add_tick("gate", 0, tick(0, observed=False))
        j.add_tick("gate", P, tick(P, observed=False))
        j.add_tick("gate", 2 * P, tick(2 * P, observed=False))
    steps = run(lock)
    assert [(s.stamp, s.previous) for s in steps] == [(0, None)]       # step 1 waits for cmd_vel 0
    lock.add_input(0, "u0")
    assert [(s.stamp, s.previous) for s in run(lock)] == [(P, "u0")]   # step 2 waits for cmd_vel 1
    free.add_input(0, "u0")
    assert [(s.stamp, s.previous) for s in run(free)] == [(0, None), (P, "u0"), (2 * P, "u0")]  # the latest


def test_first_value_for_a_stamp_wins():
    j = StepJoiner(P, ("gate",))
    j.add_tick("gate", 0, tick(0, observed=True))
    j.add_tick("gate", 0, tick(0, observed=False))
    j.add_pose(0, "first")
    j.add_pose(0, "second")
    (step,) = run(j)
    assert step.observed is True and step.pose == "first"
    b = StampBuffer()
    assert b.put(5, "a") and not b.put(5, "b") and b.get(5) == "a"
    assert b.latest_at_or_before(4) is None and b.latest_at_or_before(9) == "a"


def test_old_document_versions_are_forgotten():
    j = planner_joiner()
    for v in (1, 2, 3, 4):
        j.add_document("abstraction", v, f"A{v}")
    assert [j.document("abstraction", v) for v in (1, 2, 3, 4)] == [None, "A2", "A3", "A4"]


def test_a_step_must_be_finished_before_the_next_and_in_order():
    j = StepJoiner(P, ("gate",))
    j.add_tick("gate", 0, tick(0, observed=False))
    j.add_tick("gate", P, tick(P, observed=False))
    it = j.ready()
    step = next(it)
    with pytest.raises(RuntimeError, match="not finished"):
        next(it)
    j2 = StepJoiner(P, ("gate",))
    j2.add_tick("gate", 0, tick(0, observed=False))
    j2.finish(j2.pending(), [])
    with pytest.raises(RuntimeError, match="expected"):
        j2.finish(step, [])            # step 0 again


def test_configuration_is_checked():
    with pytest.raises(ValueError, match="period_ns"):
        StepJoiner(0, ("gate",))
    with pytest.raises(ValueError, match="tick stream"):
        StepJoiner(P, ())
    with pytest.raises(ValueError, match="'planner'"):
        StepJoiner(P, ("identification",), documents={"policy": ("planner", "policy_version")})


def test_the_protocol_modules_do_not_load_rclpy():
    code = ("import sys, blind_planner.cores.lockstep, blind_planner.cores.sim_stepper; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('rclpy', 'std_msgs', 'geometry_msgs')]; "
            "sys.exit(f'loaded {bad}' if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


def test_with_pose_in_tick_only_the_gates_pose_is_used_and_conflicts_are_counted():
    """Issue 13 item 7: a second publisher on `pose` with plausible stamps cannot replace the gate's
    poses; every differing pose is counted (before the step, after it, and for a future step)."""
    j = StepJoiner(P, ("gate",), pose_in_tick=True)
    j.add_pose(0, [9.0, 9.0])                       # an impostor's pose arrives first
    j.add_pose(0, [0.5, 3.0])                       # the gate's
    j.add_tick("gate", 0, tick(0, pose=[0.5, 3.0]))
    j.add_pose(P, [7.0, 7.0])                      # impostor, future step, before the gate's tick
    j.add_tick("gate", P, tick(P, pose=[0.4, 2.9]))   # step 1 is ready from its tick alone
    steps = [(s.stamp, s.pose.tolist()) for s in run(j)]
    assert steps == [(0, [0.5, 3.0]), (P, [0.4, 2.9])]
    assert j.pose_conflicts == 2
    j.add_pose(P, [0.4, 2.9])                      # the gate's own pose, late: no conflict
    j.add_pose(0, [8.0, 8.0])                       # an impostor for a processed step: a conflict
    assert j.pose_conflicts == 3
    assert [c[0] for c in j.take_conflicts()] == [0, P, 0] and j.take_conflicts() == []


def test_a_resent_step_repeats_its_pose_and_that_is_no_conflict():
    """A step waiting on a slow build is re-sent by the simulator every second (§3), and the gate forwards
    its pose each time: the same pose many times over is one pose; different ones beyond the cap are
    still a flood (seen in `make reliability`: 9 resends under load counted as a conflict)."""
    j = StepJoiner(P, ("gate",), pose_in_tick=True)
    for _ in range(3 * StepJoiner.MAX_TOPIC_POSES):
        j.add_pose(0, [0.5, 3.0])
    j.add_tick("gate", 0, tick(0, pose=[0.5, 3.0]))
    assert [s.pose.tolist() for s in run(j)] == [[0.5, 3.0]] and j.pose_conflicts == 0
    for i in range(StepJoiner.MAX_TOPIC_POSES + 1):
        j.add_pose(P, [0.4, 2.9 + 0.01 * i])
    assert j.pose_conflicts == 1


def test_with_pose_in_tick_a_tick_without_pose_falls_back_to_the_topic():
    j = StepJoiner(P, ("gate",), pose_in_tick=True)
    j.add_tick("gate", 0, tick(0))
    assert list(j.ready()) == []                    # observed, no pose in the tick: wait for the topic
    j.add_pose(0, [1.0, 2.0])
    assert [s.pose for s in run(j)] == [[1.0, 2.0]] and j.pose_conflicts == 0
    j.add_tick("gate", P, tick(P, observed=False, pose=None))
    assert [s.pose for s in run(j)] == [None]


def test_real_time_joiner_does_not_wait_for_the_named_document():
    """wait_for_documents=False (real time): the named version when it is in, else the newest held."""
    j = planner_joiner(wait_for_documents=False)
    j.add_tick("identification", 0, tick(0, abstraction_version=3))
    j.add_pose(0, "x0")
    j.add_document("abstraction", 2, "doc2")
    (step,) = run(j)                                                 # version 3 not in: version 2 stands in
    assert step.versions["abstraction"] == 2 and step.documents["abstraction"] == "doc2"
    j.add_document("abstraction", 3, "doc3")
    j.add_document("abstraction", 4, "doc4")
    j.add_tick("identification", P, tick(P, abstraction_version=3))
    j.add_pose(P, "x1")
    (step,) = run(j)                                                 # named and in: that one, not the newest
    assert step.documents["abstraction"] == "doc3"
    assert j.latest_document("abstraction") == (4, "doc4")
    lockstep = planner_joiner()
    lockstep.add_tick("identification", 0, tick(0, abstraction_version=3))
    lockstep.add_pose(0, "x0")
    lockstep.add_document("abstraction", 2, "doc2")
    assert run(lockstep) == []                                       # lockstep waits for version 3


def test_real_time_joiner_gives_up_steps_whose_inputs_never_come():
    """skip_lost (real time): a complete later step means the earlier one's inputs were dropped (one
    reliable writer per stream delivers in order), so the earlier steps are counted lost and skipped;
    lockstep waits (the simulator re-sends)."""
    for skip in (False, True):
        j = planner_joiner(wait_for_documents=False, skip_lost=skip, pose_in_tick=True)
        # tick 0 was sent before the subscription matched: it never comes
        for k in (1, 2):
            j.add_tick("identification", k * P, tick(k * P, pose=[float(k)], abstraction_version=0))
        steps = run(j)
        if not skip:
            assert steps == [] and j.next_stamp == 0 and j.lost_steps == 0 and j.take_lost() == []
            continue
        assert [s.stamp for s in steps] == [P, 2 * P] and j.lost_steps == 1
        assert j.take_lost() == [(0, P)] and j.take_lost() == []
        # a gap in the middle: steps 3 and 4 lost, 5 resumes; the count is cumulative
        j.add_tick("identification", 5 * P, tick(5 * P, pose=[5.0], abstraction_version=0))
        assert [s.stamp for s in run(j)] == [5 * P]
        assert j.lost_steps == 3 and j.take_lost() == [(3 * P, 5 * P)]
        # a late tick of a lost step is a processed step's input now: not kept
        assert not j.add_tick("identification", 3 * P, tick(3 * P, pose=[3.0], abstraction_version=0))


def test_real_time_joiner_does_not_skip_a_step_still_waiting_for_an_input():
    """A step whose pose is missing is lost only once a later pose has come (the pose topic is one
    writer, in order), not because a later blind tick (another writer) is complete."""
    j = StepJoiner(P, ("gate",), wait_for_previous=False, skip_lost=True)
    j.add_tick("gate", 0, tick(0))
    j.add_tick("gate", P, tick(P))
    assert run(j) == [] and j.lost_steps == 0                       # poses 0 and 1 in flight
    j.add_pose(0, "x0")
    assert [s.stamp for s in run(j)] == [0]
    j.add_tick("gate", 2 * P, tick(2 * P, observed=False))           # blind: complete without a pose
    assert run(j) == [] and j.lost_steps == 0                       # pose 1 may still come
    j.add_pose(3 * P, "x3")                                          # pose 1 overtaken: it was dropped
    assert [s.stamp for s in run(j)] == [2 * P] and j.lost_steps == 1
    assert j.take_lost() == [(P, 2 * P)]
    j.add_tick("gate", 3 * P, tick(3 * P))
    assert [(s.stamp, s.pose) for s in run(j)] == [(3 * P, "x3")] and j.lost_steps == 1


def test_a_long_gap_is_given_up_in_one_jump_and_identifications_previous_input_survives_it():
    """identification's joiner (previous input not waited for, pose in the tick): ten million lost
    steps are one jump to the next tick in (one pass, not one per step), and the resumed step gets the
    newest command at or before its previous stamp."""
    j = StepJoiner(P, ("gate",), previous_input=True, wait_for_previous=False, pose_in_tick=True, skip_lost=True)
    j.add_tick("gate", 0, tick(0, pose=[0.0]))
    assert [s.stamp for s in run(j)] == [0]
    j.add_input(0, "u0")
    far = 10_000_000 * P
    j.add_tick("gate", far, tick(far, pose=[1.0]))
    (step,) = run(j)
    assert step.stamp == far and step.previous == "u0" and list(step.pose) == [1.0]
    assert j.lost_steps == 10_000_000 - 1 and j.take_lost() == [(P, far)]


def test_a_tick_without_its_pose_waits_for_the_topic_and_skip_lost_needs_one_stream():
    """pose_in_tick: an observed tick without a pose falls back to the topic, where a second publisher
    may be (no order to rely on): a later tick does not make it lost."""
    j = planner_joiner(wait_for_documents=False, skip_lost=True, pose_in_tick=True)
    j.add_tick("identification", 0, tick(0, abstraction_version=0))                 # observed, no pose
    j.add_tick("identification", P, tick(P, pose=[1.0], abstraction_version=0))
    assert run(j) == [] and j.lost_steps == 0
    j.add_pose(0, [0.0])
    assert [s.stamp for s in run(j)] == [0, P]
    with pytest.raises(ValueError, match="skip_lost needs exactly one tick stream"):
        StepJoiner(P, ("identification", "planner"), skip_lost=True)


def test_tick_stamps_off_the_grid_or_after_the_run_are_named():
    assert tick_stamp_problem(3 * P, P, 10 * P) is None and tick_stamp_problem(10 * P, P, 10 * P) is None
    assert "not a multiple of the step period" in tick_stamp_problem(P // 2, P, 10 * P)
    assert "after the run's last step" in tick_stamp_problem(11 * P, P, 10 * P)
