"""Campaigns: many emulated runs of one machine, fault scenarios and parameter sweeps, on Dask.

* :mod:`campaign.scenarios` -- random fault scenarios in the ``--fault`` language, one seeded
  draw per run (the campaign seed and the run index, nothing else);
* :mod:`campaign.run` -- one run: the machine's motion on simulated time, watched from outside
  (the bus, the plant's truth, the drives' states) while the faults act;
* :mod:`campaign.judge` -- the verdict on a run: a required stop made within the quick-stop
  ramp's distance and latched, or the motion's figures within their limits, no confirmed frame
  lost, no axis beyond its software limits;
* :mod:`campaign.engine` -- Dask: a LocalCluster or an existing scheduler, results as they
  finish, a failed run kept with its traceback, the table written as parquet or CSV;
* :mod:`campaign.faults`, :mod:`campaign.sweep` -- the two kinds of campaign
  (``servonet campaign faults`` / ``servonet campaign sweep``).

Nothing is imported here: ``servonet --help`` must not pay for Dask or the emulator.
"""
