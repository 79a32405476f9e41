"""The words of everyday robot commands that the ``compose`` mapping reads (docs/translation.md).

Where it sits: :mod:`forcelang.commands` parses a command with these tables; nothing else reads them. Each table
maps a word or a run of words (space-separated, lower case, apostrophes dropped: "what's" is "whats") to what it
names:

- :data:`DIRECTION_WORDS`: a simple direction (``+x`` right, ``+y`` forward, ``+z`` up). The frame of "me" and
  "you": the operator stands behind the arm, facing the way it calls forward, so the operator's left and right are
  the robot's. Toward the operator or the robot's own base ("toward me", "towards you", "closer") is backward,
  away from them ("away from me", "push away") is forward.
- :data:`IMPLIED_DIRECTIONS`: verbs that imply a direction only when the command names none ("pull it" is
  backward, "pull it to the left" is left).
- :data:`MODIFIER_WORDS`: an MVV modifier. Each MVV modifier names itself; everyday words name the modifier of
  their group (:data:`MODIFIER_GROUPS`).
- :data:`IMPLIED_MODIFIERS`: verbs that imply a modifier only when the command names none ("nudge it left").
- :data:`MOVEMENT_VERBS`: verbs of movement. A movement with no direction is refused, not guessed.
- :data:`NEGATIONS`: words that negate or stop a movement; a command holding one is refused (negation is not
  parsed: "don't go left" must not push left).
- :data:`IDIOMS`: runs of words that hold a direction word but name none ("all right", "calm down"), dropped
  before parsing, or that name a modifier ("right away").
- :data:`QUESTION_WORDS`: a text that starts with one is a question, not a command.
- :data:`COPULAS`: a text with one of them and no movement verb is a statement, not a command.
- :data:`COMMON_WORDS`: real words a misspelling match must not turn into a command word ("light" is not "right").
"""

from __future__ import annotations

from forcelang.vocab import MODIFIERS

#: The MVV modifiers grouped by meaning (docs/translation.md checks them against the recorded forces).
MODIFIER_GROUPS: dict[str, tuple[str, ...]] = {
    "small": ("slightly", "lightly"),
    "large": ("greatly", "significantly"),
    "slow": ("slowly", "gradually"),
    "fast": ("quickly", "immediately"),
    "abrupt": ("sharply", "harshly"),
    "gentle": ("smoothly", "softly"),
}
GROUP_OF: dict[str, str] = {m: group for group, words in MODIFIER_GROUPS.items() for m in words}

_DIRECTIONS: dict[str, tuple[str, ...]] = {
    "right": ("right", "rightward", "rightwards", "righthand", "right hand side", "to the right", "starboard",
              "clockwise"),
    "left": ("left", "leftward", "leftwards", "lefthand", "left hand side", "to the left", "port side",
             "counterclockwise", "anticlockwise"),
    "forward": ("forward", "forwards", "ahead", "onward", "onwards", "front", "frontward", "frontwards", "away",
                "outward", "outwards", "further away", "farther away", "forth"),
    "backward": ("backward", "backwards", "back", "rearward", "rearwards", "rear", "behind", "reverse", "toward me",
                 "towards me", "toward you", "towards you", "toward us", "towards us", "toward yourself",
                 "towards yourself", "toward the base", "towards the base", "to me", "to you", "closer", "nearer",
                 "inward", "inwards", "backup", "back up", "back off"),
    "up": ("up", "upward", "upwards", "upwardly", "raise", "lift", "elevate", "higher", "above", "top", "rise",
           "ascend", "climb", "hoist", "skyward", "skywards", "toward the ceiling", "towards the ceiling", "upper"),
    "down": ("down", "downward", "downwards", "lower", "drop", "descend", "sink", "below", "bottom", "beneath",
             "downhill", "toward the floor", "towards the floor", "toward the ground", "towards the ground",
             "floorward", "dip"),
}
DIRECTION_WORDS: dict[str, str] = {w: d for d, words in _DIRECTIONS.items() for w in words}

IMPLIED_DIRECTIONS: dict[str, str] = {"pull": "backward", "draw": "backward", "tug": "backward", "yank": "backward",
                                      "retreat": "backward", "withdraw": "backward", "recede": "backward",
                                      "retract": "backward", "advance": "forward", "proceed": "forward"}

_MODIFIERS: dict[str, tuple[str, ...]] = {
    "slightly": ("slightly", "slight", "a bit", "a little", "a little bit", "a tiny bit", "a touch", "a tad",
                 "a smidge", "a hair", "just a bit", "little", "bit", "barely", "somewhat", "marginally", "minimally",
                 "a few centimeters", "a few millimeters", "a couple of centimeters", "an inch", "tiny", "small",
                 "mildly", "faintly", "weakly", "weak", "hardly", "scarcely"),
    "lightly": ("lightly", "light", "delicately", "with a light touch", "feather", "featherlight"),
    "greatly": ("greatly", "a lot", "a great deal", "lots", "much", "far", "way more", "all the way", "massively",
                "hugely", "considerably", "substantially", "big", "large", "plenty", "really far", "strongly",
                "strong", "hard", "harder", "firmly", "firm", "forcefully", "forcibly", "powerfully", "with force",
                "with strength", "full force", "a lot of force", "lots of force", "much force", "more force", "great force",
                "all your force", "all your might", "with all your strength", "heavily", "heavy", "intensely",
                "vigorously", "with power", "as hard as you can", "maximum", "max"),
    "significantly": ("significantly", "significant", "notably", "noticeably", "appreciably", "markedly"),
    "slowly": ("slowly", "slow", "slower", "slowlly", "leisurely", "unhurriedly", "take your time",
               "taking your time", "in slow motion", "at a crawl", "sluggishly"),
    "gradually": ("gradually", "gradual", "progressively", "steadily", "steady", "bit by bit", "little by little",
                  "step by step", "over time", "incrementally", "increasingly", "slowly but surely"),
    "quickly": ("quickly", "quick", "quicker", "fast", "faster", "rapidly", "rapid", "swiftly", "swift", "speedily",
                "speedy", "hastily", "briskly", "promptly", "in a hurry", "hurry", "hurry up", "as fast as you can",
                "at speed", "fast as possible", "asap", "real quick", "hurriedly", "full speed", "top speed", "high speed",
                "speed up", "at full speed"),
    "immediately": ("immediately", "immediate", "instantly", "instant", "at once", "right away", "right now",
                    "straight away", "straightaway", "now", "this instant", "without delay"),
    "sharply": ("sharply", "sharp", "suddenly", "sudden", "abruptly", "abrupt", "jerkily", "jerky", "jerk",
                "snappily", "snap", "in a jerk", "with a jerk", "jolt", "all of a sudden", "crisply", "briskly"),
    "harshly": ("harshly", "harsh", "roughly", "rough", "violently", "violent", "brutally", "aggressively",
                "aggressive", "fiercely", "savagely", "wildly", "recklessly"),
    "smoothly": ("smoothly", "smooth", "fluidly", "fluid", "evenly", "seamlessly", "fluently", "nice and smooth",
                 "glide", "glidingly"),
    "softly": ("softly", "soft", "gently", "gentle", "carefully", "careful", "with care", "tenderly", "kindly",
               "cautiously", "easy", "easily", "nice and easy", "calmly", "calm", "mellow", "ease", "gingerly"),
}
MODIFIER_WORDS: dict[str, str] = {w: m for m, words in _MODIFIERS.items() for w in words}
assert set(_MODIFIERS) == set(MODIFIERS), "every MVV modifier has its synonyms"

IMPLIED_MODIFIERS: dict[str, str] = {
    "nudge": "slightly", "tap": "slightly", "inch": "slightly", "tweak": "slightly", "budge": "slightly",
    "shove": "greatly", "heave": "greatly", "thrust": "greatly", "ram": "harshly", "slam": "harshly",
    "bash": "harshly", "smash": "harshly", "yank": "sharply", "snap": "sharply", "flick": "sharply",
    "jab": "sharply", "creep": "slowly", "crawl": "slowly", "drift": "slowly", "rush": "quickly",
    "dash": "quickly", "zip": "quickly", "zoom": "quickly", "dart": "quickly", "race": "quickly",
    "hurry": "quickly", "slide": "smoothly", "glide": "smoothly", "sweep": "smoothly", "ease": "softly",
}

MOVEMENT_VERBS: frozenset[str] = frozenset({
    "move", "moving", "moves", "go", "going", "goes", "push", "pushing", "pull", "pulling", "shove", "nudge",
    "press", "slide", "shift", "bring", "take", "put", "get", "send", "drive", "steer", "guide", "head", "travel",
    "carry", "lift", "raise", "lower", "drop", "jerk", "yank", "tap", "ease", "inch", "creep", "glide", "drift",
    "come", "reach", "swing", "sweep", "drag", "hurry", "rush", "dash", "bump", "ram", "slam", "force", "apply",
    "lean", "return", "retreat", "tug", "draw", "heave", "thrust", "bash", "smash", "snap", "flick", "jab",
    "crawl", "zip", "zoom", "dart", "race", "step", "turn", "tilt", "roll", "shake", "set", "place", "position",
    "budge", "tweak", "adjust", "displace", "transfer", "relocate", "direct", "point", "aim", "angle", "navigate",
    "proceed", "continue", "keep", "make", "do", "start", "shoot", "fly", "run", "walk", "hold", "pressing",
    "lifting", "raising", "lowering", "sliding", "shifting", "bringing", "pushed", "moved", "pulled", "motion",
    "movement", "shunt", "advance", "withdraw", "recede", "retract", "propel", "transport", "back", "pick", "pump",
})

#: Forms of "to be": a text with one and no movement verb states where something is ("the left one is better",
#: "it is up there"); it is not an instruction to move.
COPULAS: frozenset[str] = frozenset({"is", "are", "was", "were", "am", "isnt", "arent", "wasnt", "werent", "its",
                                     "thats", "theres", "heres"})

NEGATIONS: frozenset[str] = frozenset({
    "dont", "do not", "not", "never", "no", "stop", "halt", "freeze", "cancel", "abort", "nope", "neither", "nor",
    "avoid", "without", "doesnt", "didnt", "wont", "cant", "cannot", "shouldnt", "mustnt", "quit", "cease",
    "undo", "instead",
})

#: Runs that hold a direction (or modifier) word without naming one: dropped before parsing. A value is a modifier
#: the run names instead, or "".
IDIOMS: dict[str, str] = {
    "all right": "", "alright": "", "thats right": "", "youre right": "", "that is right": "", "right here": "",
    "right there": "", "right then": "", "right on": "", "right now": "immediately",
    "right away": "immediately", "thats it": "", "whats up": "", "what is up": "", "sup": "", "calm down": "",
    "slow down": "", "settle down": "", "cool down": "", "shut down": "", "power down": "", "shut up": "",
    "give up": "", "set up": "", "look forward to": "", "looking forward to": "", "be back": "", "be right back": "",
    "come back later": "", "call me back": "", "get back to me": "", "back then": "",
    "left over": "", "leftover": "", "leftovers": "", "what is left": "", "whats left": "", "is left": "",
    "i left": "", "you left": "", "we left": "", "he left": "", "she left": "", "they left": "", "up to you": "",
    "up to me": "", "sign up": "", "wake up": "", "hang on": "", "cheer up": "", "catch up": "", "keep up": "",
    "make up": "", "throw up": "", "fed up": "", "right answer": "", "right choice": "", "right thing": "",
    "way to go": "", "here we go": "", "lets go": "", "let go": "", "lots of": "", "a lot of": "",
    "come on": "", "move on": "",
}

QUESTION_WORDS: frozenset[str] = frozenset({
    "what", "whats", "where", "wheres", "who", "whos", "why", "when", "whens", "which", "whose", "how", "hows",
})

#: Common words one edit away from a command word: a token equal to one of them is never read as a misspelling.
COMMON_WORDS: frozenset[str] = frozenset({
    "light", "lights", "night", "might", "fight", "sight", "tight", "eight", "bright", "fright", "lefty", "lifts",
    "life", "lit", "lot", "lots", "let", "lets", "felt", "belt", "lent", "loft", "leaf", "lean", "dawn", "town",
    "gown", "done", "dome", "doze", "pack", "hack", "lack", "rack", "sack", "tack", "jack", "bank", "bark", "bask",
    "balk", "buck", "beck", "book", "cup", "pup", "power", "tower", "mower", "lover", "loser", "lowly", "slowed",
    "drip", "prop", "crop", "drops", "dropped", "forwarded", "lightning", "frightly", "upset", "upon", "rise",
    "raise", "rose", "rice", "ride", "rite", "write", "wright", "ripe", "ride", "bottle", "stop", "shop", "top",
    "toe", "tip", "pop", "hope", "slightest", "greatest", "great", "quite", "quiet", "quit", "soft", "sort",
    "sofa", "sharp", "shape", "share", "slow", "snow", "show", "glow", "flow", "blow", "grow", "low", "how",
    "now", "wow", "bow", "cow", "row", "fast", "last", "past", "vast", "cast", "mast", "east", "feast", "least",
    "lift", "gift", "rift", "soft", "left", "right", "down", "back", "front", "fronts", "ahead", "head",
    "bread", "read", "lead", "dead", "rear", "near", "dear", "fear", "hear", "year", "gear", "clear", "bear",
    "tear", "wear", "sear", "beard", "heard", "board", "sword", "word", "ward", "award", "reward", "toward",
    "towards", "coward", "upward", "hard", "card", "yard", "lard", "guard", "bard", "herd", "nerd",
    "weather", "whether", "leather", "rather", "father", "mother", "brother", "other", "another", "together",
    "move", "love", "dove", "cove", "have", "wave", "save", "gave", "pave", "moose", "mouse", "house", "rouse",
    "gentle", "genre", "title", "little", "kettle", "settle", "bottle", "battle", "rattle", "cattle", "wrong",
    "long", "song", "strong", "along", "among", "lower", "mower", "slower", "flower", "shower", "lover",
    "push", "bush", "rush", "mush", "gush", "hush", "lush", "pulp", "pull", "full", "dull", "bull", "hull",
    "gull", "poll", "roll", "doll", "toll", "bell", "sell", "tell", "well", "yell", "fell", "cell", "dell",
    "cute", "mute", "lute", "ship", "slip", "sip", "dip", "hip", "lip", "rip", "zip", "drop", "drum", "dram",
    "greet", "green", "grate", "grade", "gradual", "rapid", "vapid", "sleigh", "lighthouse", "tonight",
    "alright", "right", "bight", "rigid", "ridge", "fridge", "bridge", "brig", "rig", "dig", "fig", "pig", "wig",
    "rain", "raining", "rained", "rains", "raid", "raised", "trains", "speed", "spend", "sleep", "slept",
    "side", "sides", "site", "wide", "tide", "aside", "inside", "outside",
    "up", "us", "um", "uh", "ok", "okay", "hi", "hey", "yes", "yeah", "thanks", "thank", "please", "sorry",
})
