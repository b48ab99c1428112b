"""Controllers the master runs itself (cyclic torque): models, designs, laws, identification.

Usable on any machine file through its ``[axes.<name>.controller]`` table
(:mod:`master.controllers.config`); the master never imports the drives.
"""
