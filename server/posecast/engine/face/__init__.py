"""The face: action units -> ARKit blendshape weights, emotion, blinks, eyes, visemes.

Everything is specified in FACS action units (``units``: the AUs, their mapping onto the
52 ARKit blendshapes); ``expressions`` holds the emotion prototypes (Ekman's six from
EMFACS, and the disc's other directions) and the BML ``faceLexeme`` lexicon; ``speech``
turns text into phonemes (a pronunciation dictionary given by the caller, a letter-to-sound
fallback) and phonemes or TTS viseme events into a coarticulated mouth track; ``layers``
holds the timed face behaviours (lexemes, AUs, lasting shifts, speech tracks, gaze);
``model.Face`` keeps every character's face as arrays over slots and steps them all at once
(``Simulation`` calls it after the body).

Pure numpy like the rest of the engine: no I/O (the dictionary is loaded by
``posecast.formats.pronunciation``), randomness from per-slot streams, the tick the clock.
"""
