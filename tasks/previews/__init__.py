"""Pictures for people: previews of the template parts, generated heads and landmarks
(the CLI's ``template preview``, bench scripts, visual checks). No step imports these
modules, so editing a plot here re-runs no cached computation; a step whose output *is*
a picture keeps its renderer in its own folder."""
