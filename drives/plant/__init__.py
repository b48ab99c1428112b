"""Plant models: the effect library (``effects``) shared by the drive and the twin."""
