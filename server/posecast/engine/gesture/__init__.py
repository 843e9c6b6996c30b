"""Gestures from BML: the realizer, behaviours, scheduler, layers blended over the idle
pose, the lexicon, procedural gestures, the dependent-joint filter (its interface types,
blocks in and feedback events out, are ``core.feedback``)."""
