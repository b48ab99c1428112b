"""Fault injection on either bus, from one rule language.

* :mod:`fieldbus.faults.spec` -- the ``--fault`` language: text to a :class:`~fieldbus.faults.rules.FaultPlan`;
* :mod:`fieldbus.faults.rules` -- what a rule selects, when it fires, what each action does, when a
  node fault happens (the delay/jitter draw, the machine-time schedule);
* :mod:`fieldbus.faults.link` -- the rules on the bit-exact CAN link layer (``servonet demo --fault``):
  :func:`~fieldbus.faults.link.install_on_link`;
* :mod:`fieldbus.faults.local` -- the rules on the daemon's in-process bus (``servonet run --fault``):
  :func:`~fieldbus.faults.local.install_on_local_bus`.

Nothing is imported here: each user takes the module of its bus only.
"""
