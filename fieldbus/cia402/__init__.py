"""The CiA 402 vocabulary both sides of the bus speak (IEC 61800-7-201 / CiA 402-2).

What a word on the bus means, without a drive behind it: the PDS states and their statusword
coding, the controlword commands (:mod:`fieldbus.cia402.pds`), the modes of operation
(:mod:`fieldbus.cia402.modes`), the homing methods (:mod:`fieldbus.cia402.homing`), the
profile's object indices (:mod:`fieldbus.cia402.objects`) and the factor group that relates
the drive's counts to SI at the load (:mod:`fieldbus.cia402.scaling`). The drive's firmware
(``drives/cia402``) and the master (``master/``) both import it; it imports nothing above
``fieldbus``.
"""
