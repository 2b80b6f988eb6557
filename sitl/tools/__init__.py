"""Tools around the two processes: `lpvftc bench` (bench/), the wire fuzzer (fuzz.py: pure
generators; fuzz_session.py: sessions against real processes), the reliability campaign
(campaign.py), the lossy UDP link (netem.py), a ground station's tlog of a SITL flight
(tlog_export.py), and the child processes the fuzzer and the bench start and stop
(child.py)."""
