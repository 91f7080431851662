"""Registration of the atlas onto a patient: ``rigid`` (similarity ICP) then ``elastic``
(thin-plate spline). The two subpackages are independent of each other.
"""
