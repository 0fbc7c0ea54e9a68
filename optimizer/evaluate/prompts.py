"""Candidate prompts for CLIP R-Precision.

``PAPER_HEAD_PROMPTS``: the head prompts listed in the paper's supplement, verbatim (the text
says 60; the list holds 50, including its typo "a man wearing a wearing a top hat").
``PAPER_EVALUATION_PROMPTS``: the 7 prompts the paper's Table 1 averages over.

``GENERIC_PROMPTS``: our own stand-in for the 267 prompts the paper scraped from the
DreamFusion gallery (that list is not published with the paper). Written for this project:
objects, animals, food, vehicles, buildings and scenes, in the gallery's style (a short noun
phrase, often with a material or a setting), deliberately not heads, so that they act as the
"very different distribution" distractors the supplement describes, while the head prompts
are the hard negatives. Every candidate gets the training prefix ("a photo of the face of ").
"""

from __future__ import annotations

__all__ = ["PAPER_HEAD_PROMPTS", "PAPER_EVALUATION_PROMPTS", "GENERIC_PROMPTS", "PREFIX", "candidate_prompts"]

PREFIX = "a photo of the face of "

PAPER_EVALUATION_PROMPTS = (
    "an alien", "Elon Musk", "a zombie", "a sumo wrestler", "a construction worker", "a graduate student",
    "a man with a large afro",
)

PAPER_HEAD_PROMPTS = (
    "a man with a large afro",
    "a man wearing a wearing a top hat",
    "a man wearing a hat",
    "a wizard wearing a hat",
    "a man with large spiky hair",
    "a zombie",
    "an alien",
    "Batman",
    "Keanu Reeves",
    "Rihanna",
    "Shaq",
    "Jackie Chan",
    "a senior citizen",
    "a doctor",
    "a graduate student",
    "a sumo wrestler",
    "a construction worker",
    "Leonardo DiCaprio",
    "Cristiano Ronaldo",
    "Ryan Gosling",
    "Margot Robbie",
    "Elon Musk",
    "Dwayne Johnson",
    "Shrek",
    "a lawyer",
    "a teenager",
    "a gardener",
    "a pilot",
    "a firefighter",
    "a soldier",
    "a scientist",
    "a police officer",
    "a Jedi",
    "Godzilla",
    "James Bond",
    "Bill Gates",
    "Lionel Messi",
    "LeBron James",
    "Roger Federer",
    "an astronaut",
    "a man with a large chin",
    "a man wearing a baseball hat",
    "a female scientist",
    "Santa Claus",
    "Hulk",
    "an anime character",
    "Cloud Strife",
    "a man with a swollen face",
    "Jeff Bezos",
    "Mark Zuckerberg",
)

GENERIC_PROMPTS = (
    # objects
    "a brass pocket watch", "a ceramic teapot with blue flowers", "a wooden rocking chair", "a red umbrella",
    "a stack of old books", "a leather backpack", "a glass bottle of olive oil", "an acoustic guitar",
    "a vintage typewriter", "a pair of running shoes", "a porcelain vase", "a cast iron frying pan",
    "a desk lamp made of copper", "a wicker basket full of apples", "a rusty anchor", "a snow globe",
    "a chess board mid-game", "a violin on a velvet cloth", "a bicycle helmet", "an hourglass with blue sand",
    "a candle in a lantern", "a toy robot made of tin", "a kitchen blender", "a set of paint brushes",
    "a telescope on a tripod", "a wooden treasure chest", "a mechanical keyboard", "a bouquet of tulips",
    # animals
    "a corgi sitting on the grass", "a tabby cat asleep on a windowsill", "an owl on a branch", "a sea turtle",
    "a red fox in the snow", "a goldfish in a bowl", "a hummingbird drinking nectar", "a sleeping koala",
    "a chameleon on a leaf", "a flock of flamingos", "a horse galloping on a beach", "a hedgehog in autumn leaves",
    "a jellyfish glowing in the dark", "a parrot with green feathers", "a frog on a lily pad", "a snail on a mushroom",
    # food
    "a stack of pancakes with syrup", "a bowl of ramen", "a slice of pepperoni pizza", "a chocolate layer cake",
    "a basket of croissants", "a plate of sushi", "a cup of cappuccino with latte art", "a pineapple",
    "a bunch of grapes", "a hamburger with fries", "a jar of honey", "a bowl of strawberries",
    # vehicles
    "a steam locomotive", "a red sports car", "a sailboat on a calm sea", "a hot air balloon",
    "a vintage motorcycle", "a yellow school bus", "a fighter jet", "a wooden canoe", "a tractor in a field",
    "a submarine", "a space shuttle on the launch pad", "a tram in the rain",
    # buildings and scenes
    "a lighthouse on a cliff", "a medieval castle", "a log cabin in the woods", "a windmill by a canal",
    "a pagoda in the mist", "a greenhouse full of plants", "a treehouse", "a desert with sand dunes",
    "a waterfall in a forest", "a snowy mountain peak", "a city skyline at night", "a small island with a palm tree",
    "a field of sunflowers", "a stone bridge over a river", "a volcano erupting", "a coral reef",
    "a library with tall shelves", "a cozy living room with a fireplace", "a train station at dawn",
    "a lunar landscape with craters",
)


def candidate_prompts(extra: tuple[str, ...] | list[str] = ()) -> list[str]:
    """Head prompts, generic prompts and ``extra`` (e.g. the evaluated bundles' own prompts),
    without duplicates (case-insensitive), unprefixed, in that order."""
    seen: set[str] = set()
    out = []
    for p in (*PAPER_HEAD_PROMPTS, *GENERIC_PROMPTS, *extra):
        key = p.strip().lower()
        if key and key not in seen:
            seen.add(key)
            out.append(p.strip())
    return out
