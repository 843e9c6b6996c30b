"""The animation engine: pure numpy, no I/O, no clock, no sockets, no asyncio.

Arrays in, arrays out; randomness from seeded per-character generators; the tick number is
the clock. Five wings, each importing only the ones before it (``tests/engine/
test_architecture.py`` checks this and that no import cycle exists anywhere):

1. ``core``: rotations (quaternions, exponential maps), kinematics, leg IK, the canonical
   skeleton, Perlin noise, the emotion model, per-slot random streams (``rng``), the
   per-slot array storage (``slots``) and the BML interface of the layers (``feedback``:
   what they read of a block, the feedback events every tick's output carries). Used by
   everything; runs every tick.
2. ``database``: the in-memory motion database (``motiondb``: concatenated read-only frame
   arrays plus clip tables, PCA models) and its build at ``db build`` time only: clip
   assembly (``build``), idle segmentation, gesture annotation, PCA, shift emotions, the
   synthetic starter database. File I/O of databases lives in ``posecast.formats.database``.
3. ``idle``: the crowd as arrays (``crowd.Crowd.step`` is the tick), decisions and clip
   selection, the idle library, profiles, idle-quality measures; ``kernels/`` holds the
   batched pose pipeline (``types``, the numpy ``reference``, the numba ``compiled``).
4. ``face``: every character's face (FACS action units -> the 52 ARKit blendshapes,
   emotion prototypes, micro-motion, blinks, eyes, timed face behaviours, speech visemes;
   ``face.model.Face.step``, after the body).
5. ``gesture``: the BML realizer (blocks -> timed gesture layers, face rows and feedback
   events), behaviours, the scheduler, gesture layers, the lexicon, procedural gestures,
   the dependent-joint filter.

``simulation.Simulation`` (between ``face`` and ``gesture``) is the front door: a crowd
and its faces with a character roster, stepped one tick at a time;
``gesture.realizer.Realizer`` wraps it with BML.
"""
