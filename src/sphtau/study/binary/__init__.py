"""The binary AGB wind study of thesis chapter 4 (``sphtau sim study binary``): the runs and their plan
(:mod:`~sphtau.study.binary.run`; the 1D launch state in :mod:`~sphtau.study.binary.launch`, combining studies in
:mod:`~sphtau.study.binary.combine`), the measurements on snapshots (:mod:`~sphtau.study.binary.measure`) and the
figures (:mod:`~sphtau.study.binary.figures`)."""
