"""The binary AGB wind study of thesis chapter 4 (``sphtau sim study binary``): the runs and their plan
(:mod:`~sphtau.study.binary.run`), the measurements on snapshots (:mod:`~sphtau.study.binary.measure`) and the
figures (:mod:`~sphtau.study.binary.figures`)."""
