"""The search's fault log (`safety.search.FaultLog`): a lasting fault is said once a spell."""


def test_a_lasting_fault_is_logged_when_it_starts_and_then_every_fiftieth_step(caplog):
    """A fault repeated step after step (its numbers changing) is said once, then with its
    count every 50 steps; a fault-free step ends the spell, so the next fault is news."""
    import logging

    from nerfcbf_drake.safety.search import FaultLog

    faults = FaultLog(every=50)
    with caplog.at_level(logging.WARNING, logger="nerfcbf_drake.safety.search"):
        for k in range(120):
            faults.log(k, f"odom: older than source_timeout ({0.2 + 0.1 * k:.3f} s)")
        faults.clear()
        faults.log(120, "odom: older than source_timeout (0.160 s)")
        faults.log(121, "odom: stamps out of order")
    said = [r.getMessage() for r in caplog.records]
    assert said[0] == "step 0: odom: older than source_timeout (0.200 s); braking"
    assert said[1].startswith("step 50: ") and said[1].endswith("(51 steps in a row)")
    assert said[2].startswith("step 100: ") and said[2].endswith("(101 steps in a row)")
    assert said[3:] == [
        "step 120: odom: older than source_timeout (0.160 s); braking",
        "step 121: odom: stamps out of order; braking",
    ]
