"""The shared, read-only motion database (``motiondb``) and everything that builds it
(run at ``db build`` time, never in the tick)."""
