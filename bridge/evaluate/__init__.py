"""The evaluation (`armbridge evaluate`): the simulated patient doing standard tasks under each control scheme.

    tasks.py    the tasks as trial specifications (TAC reach-and-orient, feeding, a Fitts sequence): pure
    metrics.py  every figure of a trial from its recorded pose, and the aggregate: pure (docs/evaluation.md)
    runner.py   a trial: the daemon against the forked simulator in lockstep, one recording per trial
    report.py   the Markdown report and its plots
    cli.py      `armbridge evaluate`
"""
