"""The catalogue of the 21 measurements of the paper's Table 1: names, types, ANSUR II variables.

What every stage may need to know of a measurement without measuring anything (the fit's key
order, the survey's columns, a report's labels); imports nothing of the package but this.
Entry points: `LANDMARKS` (21 `Landmark` records, Table 1 order by key) and `KEYS`. How each
is measured is `crowd.analysis.landmarks`.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Landmark:
    """One measurement of the paper's Table 1.

    key : stable snake_case name (`waist_girth`).
    paper_id : its row in Table 1 (1..21; the paper uses the body's right side).
    kind : Table 1's type: 'G' girth, 'OG' open girth, 'L' length.
    ansur2 : the ANSUR II variable it corresponds to, or a difference of two
        ('crotchlengthomphalion - crotchlengthposterioromphalion'); None where ANSUR II has no
        counterpart.
    table2 : the ANSUR (1988) measurement number Table 2 gives, as printed ('119-73').
    definition : how it is measured here, in one line.
    relative : the landmark measures what `ansur2` is, but not as ANSUR measured it, by an
        amount the mesh cannot tell (`crowd.analysis.landmarks`): survey values become a template's
        targets as ratios to the survey's mean (the crotch curves: of their excess over the
        rise; `crowd.sizing.anthropometry.to_template`).
    """

    key: str
    paper_id: int
    kind: str
    ansur2: str | None
    table2: str
    definition: str
    relative: bool = False

    def ansur2_variables(self) -> tuple[str, ...]:
        """The ANSUR II column names `ansur2` uses (none, one, or two for a difference)."""
        if self.ansur2 is None:
            return ()
        return tuple(part.strip() for part in self.ansur2.split(" - "))


LANDMARKS: tuple[Landmark, ...] = (
    Landmark("ankle_girth", 1, "G", "anklecircumference", "06",
             "minimum girth perpendicular to the lower leg over 60-90% of knee to ankle (ANSUR: "
             "least girth just above the malleoli; Table 1: at the ankle joint)"),
    Landmark("calf_girth", 2, "G", "calfcircumference", "29",
             "maximum girth perpendicular to the lower leg over 15-60% of knee to ankle (ANSUR: "
             "maximum; Table 1: 1/3 of knee to ankle)"),
    Landmark("knee_girth", 3, "G", None, "72",
             "girth at the knee joint, perpendicular to the mean of the thigh and calf axes "
             "(Table 1); ANSUR II has no knee circumference"),
    Landmark("thigh_girth", 4, "G", "thighcircumference", "104",
             "girth perpendicular to the thigh where its bone reaches 1.8% of stature (30 mm) "
             "below the crotch (ANSUR: gluteal furrow; Table 1: 1/4 of hip to knee)"),
    Landmark("wrist_girth", 5, "G", "wristcircumference", "127",
             "girth perpendicular to the forearm at the wrist joint (Table 1; ANSUR: at the "
             "stylion)"),
    Landmark("upper_arm_girth", 6, "G", "bicepscircumferenceflexed", "12",
             "girth perpendicular to the upper arm at mid-length (ANSUR: biceps level, flexed; "
             "Table 1: 1/4 of shoulder to elbow)"),
    Landmark("hip_girth", 7, "G", "buttockcircumference", "24",
             "horizontal girth at the buttock point, estimated 23% of the way from the crotch "
             "up to the waist (ANSUR II's mean buttock height: women 26%, men 20%)"),
    Landmark("waist_girth", 8, "G", "waistcircumference", "114",
             "horizontal girth at the omphalion level, estimated 27% of the way from the hip "
             "joints to the neck joint (ANSUR II: at the omphalion)"),
    Landmark("front_lower_torso", 9, "OG",
             "crotchlengthomphalion - crotchlengthposterioromphalion", "40-43",
             "surface length in the mid-sagittal plane from the waist level in front down to "
             "the crotch point (the curve's lowest point; ANSUR's split may lie elsewhere: "
             "relative)", relative=True),
    Landmark("back_lower_torso", 10, "OG", "crotchlengthposterioromphalion", "43",
             "surface length in the mid-sagittal plane from the crotch point up to the waist "
             "level at the back (into the gluteal cleft, which a tape would bridge: relative)",
             relative=True),
    Landmark("chest_girth", 11, "G", "chestcircumference", "34",
             "horizontal girth at the bust point, estimated 45% of the way from the waist up to "
             "the neck joint, under the arms (ANSUR II's mean chest height: women 48%, men "
             "53%: relative)", relative=True),
    Landmark("back_width", 12, "L", "biacromialbreadth", "11",
             "distance between the acromions, each taken 1.8% of stature (30 mm) outside its "
             "shoulder joint (ANSUR: biacromial breadth, as Table 2 ties it; Table 1: the "
             "width of the back half of the torso between the top spine and neck joints)"),
    Landmark("chest_width", 13, "L", "chestbreadth", "33",
             "left-right extent of the torso at the chest girth's level (ANSUR: chest breadth "
             "at the bust point, between the hanging arms; Table 1 uses the upper chest)",
             relative=True),
    Landmark("inside_leg", 14, "L", "crotchheight", "39",
             "height of the crotch point above the soles (ANSUR crotch height)"),
    Landmark("waist_knee_length", 15, "L", "waistheightomphalion - kneeheightmidpatella",
             "119-73", "height of the waist level above the knee joint (ANSUR's midpatella is "
             "taken at the knee joint)"),
    Landmark("waist_height", 16, "L", "waistheightomphalion", "119",
             "height of the waist level above the soles"),
    Landmark("back_length", 17, "L", "waistbacklength", "111",
             "surface length along the back's midline from the waist level up to the "
             "cervicale's, 0.9% of stature (15 mm) above the neck joint (ANSUR: cervicale to "
             "waist; Table 1: neck to spine joint)"),
    Landmark("upper_arm_length", 18, "L", "acromionradialelength", "92",
             "acromion to the elbow joint with the arm hanging: the acromion's height above the "
             "shoulder joint, 2.1% of stature (35 mm), plus the joint-to-joint length (ANSUR: "
             "acromion to radiale; Table 1: shoulder to elbow joint)"),
    Landmark("forearm_length", 19, "L", "radialestylionlength", "88",
             "elbow joint to wrist joint along the bone"),
    Landmark("scye_length", 20, "L", None, "90",
             "vertical distance from the top spine joint (where the arms branch) to the neck "
             "joint (Table 1); ANSUR II has no scye depth"),
    Landmark("body_height", 21, "L", "stature", "100",
             "top of the head above the soles, vertically"),
)
KEYS = tuple(lm.key for lm in LANDMARKS)
