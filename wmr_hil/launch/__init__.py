"""Launching the stack's processes for one run and watching it: the parts ``wmr-hil demo`` composes.

supervisor.py   start each process (``wmr-hil VERB``) with its own log, notice one exiting, stop
                them in order; the launcher's own SIGINT / SIGTERM as a stop event
monitor.py      what the bus shows while the run goes: the true path, the commands and their
                latency, the servo's mode, each process's Health; the live progress line
summary.py      the run folder's files, the outcome, summary.json and plot.png
"""
