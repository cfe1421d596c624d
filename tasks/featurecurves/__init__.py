"""The feature-curve library (§7): plane-section chains, the 2D image transfer of the hard
curves, curve records and their checks. Shared by the ``template_curves`` step and the
per-target ``curves`` step, so both define a curve with the same code, and neither step
folder imports the other."""
