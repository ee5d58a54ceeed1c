"""The design model: the bicycle model with Pacejka tyres, numeric (numpy) and symbolic
(CasADi) from one definition (:mod:`.bicycle`), and its identification from drifts logged on
the MuJoCo car (:mod:`.identification`)."""
