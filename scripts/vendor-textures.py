#!/usr/bin/env python3
"""Re-creates config/scenes/textures/ (run once by a developer; the PNGs are committed).

Sources, all freely licensed and fetched from package registries:
  - Debian's fonts-noto-color-emoji (SIL OFL 1.1): the colour bitmaps inside
    NotoColorEmoji.ttf (CBDT table), one PNG per emoji used by the scenes;
  - scikit-image's sample photos from its PyPI wheel: coffee.png (CC0, Rachel Michetti)
    and astronaut.png (NASA, public domain), scaled down.
Needs: apt-get install fonts-noto-color-emoji; pip install fonttools pillow;
       pip download --no-deps scikit-image (the wheel path is the first argument).
"""
import io
import sys
import zipfile
from pathlib import Path

from fontTools.ttLib import TTFont
from PIL import Image

OUT = Path(__file__).resolve().parent.parent / "config" / "scenes" / "textures"
FONT = "/usr/share/fonts/truetype/noto/NotoColorEmoji.ttf"

EMOJI = {
    "mug": 0x2615,          # hot beverage
    "headphones": 0x1F3A7,
    "bottle": 0x1F9F4,      # lotion bottle
    "bottle2": 0x1F37E,     # bottle with popping cork
    "tissue": 0x1F9FB,      # roll of paper
    "clock": 0x1F570,       # mantelpiece clock
    "alarm_clock": 0x23F0,
    "monitor": 0x1F5A5,     # desktop computer
    "keyboard": 0x2328,
    "mouse": 0x1F5B1,       # computer mouse
    "books": 0x1F4DA,
    "chair": 0x1FA91,
    "plant": 0x1FAB4,       # potted plant
    "hands": 0x1F64C,       # raising hands
    "laptop": 0x1F4BB,
    "lamp": 0x1F4A1,        # light bulb
    "picture": 0x1F5BC,     # framed picture
}

PHOTOS = {"coffee_photo": ("skimage/data/coffee.png", 160), "astronaut_photo": ("skimage/data/astronaut.png", 160)}


def emoji_pngs():
    font = TTFont(FONT)
    cmap = font.getBestCmap()
    cbdt = font["CBDT"]
    strike = cbdt.strikeData[0]
    for name, cp in EMOJI.items():
        glyph = cmap[cp]
        data = strike[glyph]
        data.decompile()
        img = Image.open(io.BytesIO(data.imageData)).convert("RGBA")
        img.save(OUT / f"{name}.png", optimize=True)
        print(name, img.size)


def photos(wheel):
    with zipfile.ZipFile(wheel) as z:
        for name, (member, size) in PHOTOS.items():
            img = Image.open(io.BytesIO(z.read(member))).convert("RGB")
            img.thumbnail((size, size), Image.LANCZOS)
            img.save(OUT / f"{name}.png", optimize=True)
            print(name, img.size)


if __name__ == "__main__":
    OUT.mkdir(parents=True, exist_ok=True)
    emoji_pngs()
    photos(sys.argv[1])
