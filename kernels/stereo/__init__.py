"""Three-view stereo in the style of MPEG's DERS (thesis 003, §3.2.1).

``reference`` is the NumPy specification: integer views, adaptive-weight costs (Eq. 34),
semi-global aggregation and the winners, then the float post-steps every backend shares
(sub-pixel refinement, left-right consistency, confidence, median). ``opencl`` (with
``stereo.cl``) and ``taichi`` compute the integer part, equal to the reference bit for bit.
"""
