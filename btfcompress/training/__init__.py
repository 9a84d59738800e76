"""Training of the learned light models: the neural trainer the codec calls.

``btfcompress encode --basis neural`` trains through
:func:`btfcompress.models.load_trainer`, which finds :mod:`.neural` here (so a
plain wheel install trains) or a third party's trainer under the entry point
group ``btfcompress.trainers``.
"""
