"""Control: the admittance law (seed 001 eq. 1-2) and the safety supervisor."""
