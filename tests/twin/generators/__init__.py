"""Independent generators of "measured" closed-loop recordings, for the twin's held-out tests.

Test and benchmark support only: two integrators written for this purpose (``ivp_plant``,
``euler_plant``), reference families (``references``), random cases (``cases``) and the twin's
view of a case's true model (``truth``, the oracle). The physics modules import nothing from
the twin or the drive.
"""
