"""Lookup tables of the Marching Cubes 33 algorithm (Lewiner et al. 2003).

The raw tables below are Thomas Lewiner's ``LookUpTable.h`` as distributed
(base64-encoded int8 arrays) by scikit-image in
``skimage/measure/_marching_cubes_lewiner_luts.py``; the classic
(Lorensen) table was dropped. scikit-image is BSD-3-Clause licensed:

    Copyright (C) 2019, the scikit-image team. All rights reserved.
    Redistribution and use in source and binary forms, with or without
    modification, are permitted provided that the following conditions are
    met: 1. Redistributions of source code must retain the above copyright
    notice, this list of conditions and the following disclaimer.
    2. Redistributions in binary form must reproduce the above copyright
    notice, this list of conditions and the following disclaimer in the
    documentation and/or other materials provided with the distribution.
    3. Neither the name of skimage nor the names of its contributors may be
    used to endorse or promote products derived from this software without
    specific prior written permission. THIS SOFTWARE IS PROVIDED BY THE
    AUTHOR ``AS IS'' AND ANY EXPRESS OR IMPLIED WARRANTIES ARE DISCLAIMED.

Reference: T. Lewiner, H. Lopes, A. W. Vieira, G. Tavares. Efficient
implementation of Marching Cubes' cases with topological guarantees.
Journal of Graphics Tools 8(2):1-15, 2003.

:func:`resolved_tables` flattens Lewiner's "big switch" (which tiling to use
for a cube given the outcome of its face and interior tests) into plain
arrays, so the C kernels behind :mod:`mcube.stages.mc_engine` need no
per-case code: a cube index and the bits of its face tests select an entry,
and an entry names one tiling, or two tilings and the interior test that
chooses between them.

Cube conventions (Lewiner's): corner ``n`` sits at offset ``(x, y, z)`` with
0:(0,0,0) 1:(1,0,0) 2:(1,1,0) 3:(0,1,0) 4:(0,0,1) 5:(1,0,1) 6:(1,1,1)
7:(0,1,1); the case index has bit ``n`` set when corner ``n`` is above the
isovalue. Edges 0-3 join corners 0-1, 1-2, 2-3, 3-0; edges 4-7 join 4-5,
5-6, 6-7, 7-4; edges 8-11 join 0-4, 1-5, 2-6, 3-7; "edge" 12 is a vertex
inside the cube used by some tilings.
"""
from __future__ import annotations

import base64
import zlib
from functools import lru_cache
from typing import NamedTuple

import numpy as np

# fmt: off
# static const char cases[256][2]
CASES = (
    (256, 2),
    """
AP8BAAEBAgABAgMAAgMFAAEDAgEDAwUBAgUFBAUJCAABBAICAwQFAgQCBgIGCQsAAwgFBQcDCQEG
EA4DDAwFGAEFAwECBAUDAwYHAAUKCQAEAwYEBgsOAQYRDAQLBgUZAggFBwUMCAEGEgwFDgcFHAYV
CwQMDwUeCgUGIAYnAgwBBgQAAwUGAAIGBgMFCw4AAwkGBQcEDAEFDgsDCQQFGgMKBgYHBQwCBhMK
AQwNBhgHBwwJDQEHCQwUBiEHDQMMAgoGBwUNCwIFEAwHCAMFHQYWCgIMEQYbDgkGIgUnAg4FFA4F
CQUFIAsKBiMFKQIQDBcGJQcOAxAGLgQGAxUBCAEHAwIEAQYBAwcHAQYKDAACBwUGBgwLAQUPCQIO
BgUbAgkFCAYNDgIGFAwGCgMGGQUSCAIMEAUfCwkFIgYoAg0DCwcCBg4MAwcGDQAMDgcIBhcMCgoE
BhwMFQcKBikDDQUVCQMLCAUhDBYHCwYqAw4OCwUkBiwCEQYvAxIEBwEJAgsGCAYPCgAFEQwICwcG
GgUTDgQMEgYdCAQFIwUoAg8FFgsFDBMGHg4KBiQGKwQECQcFJQcPAxEFLAITAxYBCgUXDAsOCAYf
CQYHDAUqAw8LCwYmBi0EBQUtAxMCFQELCAUFJgUrAhIFLgMUAhYBDAUvAhQDFwENAhcBDgEPAP8=
""",
)

# static const char tiling1[16][3]
TILING1 = (
    (16, 3),
    """
AAgDAAEJAQIKAwsCBAcICQUECgYFBwYLBwsGCgUGCQQFBAgHAwILAQoCAAkBAAMI
""",
)

# static const char tiling2[24][6]
TILING2 = (
    (24, 6),
    """
AQgDCQgBAAsCCAsABAMABwMECQIKAAIJAAUEAQUAAwoBCwoDAQYFAgYBBwIDBgIHCQcIBQcJBggE
CwgGCgQJBgQKCwUKBwULCwoFBwsFCgkEBgoEBgQICwYICQgHBQkHBwMCBgcCAQUGAgEGAwEKCwMK
AAQFAQAFCQoCAAkCBAADBwQDAAILCAALAQMICQEI
""",
)

# static const char tiling3_1[24][6]
TILING3_1 = (
    (24, 6),
    """
AAgDAQIKCQUEAAgDAwAICwcGAQkAAgMLAAEJCAQHCQABBQoGAQIKCQUECgECBgsHCAQHAwsCAgML
CgYFBQoGBAcIBAkFBwYLBQkECwYHBgoFCAcECwMCBQYKBwQIAgsDAgEKBwsGCgIBBAUJAQAJBgoF
CQEABwQIAAkBCwMCCAADBgcLBAUJAwgAAwgACgIB
""",
)

# static const char tiling3_2[24][12]
TILING3_2 = (
    (24, 12),
    """
CgMCCggDCgEACAoAAwQIAwUEAwAJBQMJBggHBgAIBgsDAAYDCwADCwkACwIBCQsBBwkEBwEJBwgA
AQcABgEKBgABCQAGCQYFBAoFBAIKBAkBAgQBBwILBwECBwYKAQcKAgcLAgQHAgMIBAIIBQsGBQML
BQoCAwUCCAYHCAoGCAQFCggFCwUGCwkFCwcECQsEBgULBQkLBAcLBAsJBwYIBgoIBQQIBQgKBgsF
CwMFAgoFAgUDCwcCBwQCCAMCCAIECwIHAgEHCgYHCgcBBQoECgIEAQkEAQQCCgEGAQAGBgAJBQYJ
BAkHCQEHAAgHAAcBAwALAAkLAQILAQsJBwgGCAAGAwsGAwYACAQDBAUDCQADCQMFAgMKAwgKAAEK
AAoI
""",
)

# static const char tiling4_1[8][6]
TILING4_1 = (
    (8, 6),
    """
AAgDBQoGAAEJCwcGAQIKCAQHCQUEAgMLBAUJCwMCCgIBBwQICQEABgcLAwgABgoF
""",
)

# static const char tiling4_2[8][18]
TILING4_2 = (
    (8, 18),
    """
CAUABQgGAwYIBgMKAAoDCgAFCQYBBgkHAAcJBwALAQsACwEGCgcCBwoEAQQKBAEIAggBCAIHCwQD
BAsFAgULBQIJAwkCCQMEAwQLBQsECwUCCQIFAgkDBAMJAgcKBAoHCgQBCAEEAQgCBwIIAQYJBwkG
CQcACwAHAAsBBgELAAUIBggFCAYDCgMGAwoABQAK
""",
)

# static const char tiling5[48][9]
TILING5 = (
    (48, 9),
    """
AggDAgoICgkIAQsCAQkLCQgLBAEJBAcBBwMBCAUECAMFAwEFAAoBAAgKCAsKCwQHCwIEAgAEBwAI
BwYABgIACQMACQUDBQcDAwYLAwAGAAQGAwkAAwsJCwoJBQIKBQQCBAACCQYFCQAGAAIGAAcIAAEH
AQUHCgABCgYABgQABgMLBgUDBQEDCgcGCgEHAQMHAQQJAQIEAgYECwECCwcBBwUBCAIDCAQCBAYC
AgUKAgMFAwcFBwoGBwgKCAkKBgkFBgsJCwgJBQgEBQoICgsIBAsHBAkLCQoLBAcLBAsJCQsKBQQI
BQgKCggLBgUJBgkLCwkIBwYKBwoICAoJAgoFAgUDAwUHCAMCCAIEBAIGCwIBCwEHBwEFAQkEAQQC
AgQGCgYHCgcBAQcDBgsDBgMFBQMBCgEACgAGBgAEAAgHAAcBAQcFCQUGCQYAAAYCBQoCBQIEBAIA
AwAJAwkLCwkKAwsGAwYAAAYECQADCQMFBQMHBwgABwAGBgACCwcECwQCAgQAAAEKAAoICAoLCAQF
CAUDAwUBBAkBBAEHBwEDAQILAQsJCQsIAgMIAggKCggJ
""",
)

# static const char tiling6_1_1[48][9]
TILING6_1_1 = (
    (48, 9),
    """
BgUKAwEICQgBCwcGCQMBAwkIAQIKBwAEAAcDAwAIBQIGAgUBBQQJAgALCAsACgYFCAIAAggLCgYF
AAQDBwMEAwAIBgQKCQoECAMACgcFBwoLCAQHCgACAAoJBwYLAAIJCgkCAgMLBAEFAQQAAAEJBgMH
AwYCCQABCwQGBAsICwcGAQUABAAFAAEJBwULCgsFBAcIAQMKCwoDCQUECwEDAQsKCgECCAUHBQgJ
CAQHAgYBBQEGAQIKBAYICwgGAgMLBQcJCAkHCwIDCQYEBgkKCQUEAwcCBgIHBAUJAgcDBwIGAwIL
BAYJCgkGCwMCCQcFBwkICgIBCAYEBggLBwQIAQYCBgEFAgEKBwUICQgFBAUJAwELCgsBCAcECgMB
AwoLCQEACwUHBQsKBgcLAAUBBQAEAQAJBgQLCAsECQEABwMGAgYDCwMCBQEEAAQBCwYHCQIAAgkK
BwQIAgAKCQoAAAMIBQcKCwoHCAADCgQGBAoJBQYKAwQABAMHBQYKAAIICwgCCQQFCwACAAsICAAD
BgIFAQUCCgIBBAAHAwcABgcLAQMJCAkDCgUGCAEDAQgJ
""",
)

# static const char tiling6_1_2[48][27]
TILING6_1_2 = (
    (48, 27),
    """
AQwDDAoDBgMKAwYIBQgGCAUMDAkIAQkMDAUKAQwDAQsMCwEGCQYBBgkHDAcJCQgMDAgDCwcMBAwA
BAEMAQQKBwoECgcCDAIHBwMMDAMAAQIMBgwCBgMMAwYIBQgGCAUADAAFBQEMDAECAwAMAAwCDAkC
BQIJAgULBAsFCwQMDAgLAAgMDAQJAAwCAAoMCgAFCAUABQgGDAYICAsMDAsCCgYMBAwADAUACgAF
AAoDBgMKAwYMDAcDBAcMDAYFBAwGDAgGAwYIBgMKAAoDCgAMDAkKBAkMDAAIBQwHBQgMCAUACgAF
AAoDDAMKCgsMDAsHCAMMAgwAAggMCAIHCgcCBwoEDAQKCgkMDAkACAQMAgwADAsABwALAAcJBgkH
CQYMDAoJAgoMDAYLBQwBBQIMAgULBAsFCwQDDAMEBAAMDAABAgMMBwwDBwAMAAcJBgkHCQYBDAEG
BgIMDAIDAAEMBgwEBgkMCQYBCwEGAQsADAALCwgMDAgECQAMBQwBDAYBCwEGAQsABwALAAcMDAQA
BQQMDAcGBQwHDAkHAAcJBwALAQsACwEMDAoLBQoMDAEJAwwBDAgBBAEIAQQKBwoECgcMDAsKAwsM
DAcIAwwBAwkMCQMECwQDBAsFDAULCwoMDAoBCQUMBwwFBwoMCgcCCAIHAggBDAEICAkMDAkFCgEM
BgwCDAcCCAIHAggBBAEIAQQMDAUBBgUMDAQHBgwEDAoEAQQKBAEIAggBCAIMDAsIBgsMDAIKBwwF
DAsFAgULBQIJAwkCCQMMDAgJBwgMDAMLBAwGBAsMCwQDCQMEAwkCDAIJCQoMDAoGCwIMBwwDDAQD
CQMEAwkCBQIJAgUMDAYCBwYMDAUEAwwHAwQMBAMJAgkDCQIFDAUCAgYMDAYHBAUMBgwEDAsEAwQL
BAMJAgkDCQIMDAoJBgoMDAILBQwHBQsMCwUCCQIFAgkDDAMJCQgMDAgHCwMMBAwGBAoMCgQBCAEE
AQgCDAIICAsMDAsGCgIMAgwGAgcMBwIIAQgCCAEEDAQBAQUMDAUGBwQMBQwHDAoHAgcKBwIIAQgC
CAEMDAkIBQkMDAEKAQwDDAkDBAMJAwQLBQsECwUMDAoLAQoMDAUJAQwDAQgMCAEECgQBBAoHDAcK
CgsMDAsDCAcMBwwFBwkMCQcACwAHAAsBDAELCwoMDAoFCQEMAQwFAQYMBgELAAsBCwAHDAcAAAQM
DAQFBgcMBAwGDAkGAQYJBgELAAsBCwAMDAgLBAgMDAAJAwwHDAAHCQcABwkGAQYJBgEMDAIGAwIM
DAEAAQwFDAIFCwUCBQsEAwQLBAMMDAAEAQAMDAMCAAwCAAsMCwAHCQcABwkGDAYJCQoMDAoCCwYM
AAwCDAgCBwIIAgcKBAoHCgQMDAkKAAkMDAQIBwwFDAgFAAUIBQAKAwoACgMMDAsKBwsMDAMIBgwE
BggMCAYDCgMGAwoADAAKCgkMDAkECAAMAAwEAAUMBQAKAwoACgMGDAYDAwcMDAcEBQYMAgwADAoA
BQAKAAUIBggFCAYMDAsIAgsMDAYKAgwAAgkMCQIFCwUCBQsEDAQLCwgMDAgACQQMAgwGDAMGCAYD
BggFAAUIBQAMDAEFAgEMDAADAAwEDAEECgQBBAoHAgcKBwIMDAMHAAMMDAIBAwwBDAsBBgELAQYJ
BwkGCQcMDAgJAwgMDAcLAwwBAwoMCgMGCAYDBggFDAUICAkMDAkBCgUM
""",
)

# static const char tiling6_2[48][15]
TILING6_2 = (
    (48, 15),
    """
AQoDBgMKAwYIBQgGCAUJAQsDCwEGCQYBBgkHCAcJBAEAAQQKBwoECgcCAwIHBgMCAwYIBQgGCAUA
AQAFAAkCBQIJAgULBAsFCwQIAAoCCgAFCAUABQgGCwYIBAUACgAFAAoDBgMKAwYHBAgGAwYIBgMK
AAoDCgAJBQgHCAUACgAFAAoDCwMKAggACAIHCgcCBwoECQQKAgsABwALAAcJBgkHCQYKBQIBAgUL
BAsFCwQDAAMEBwADAAcJBgkHCQYBAgEGBgkECQYBCwEGAQsACAALBQYBCwEGAQsABwALAAcEBQkH
AAcJBwALAQsACwEKAwgBBAEIAQQKBwoECgcLAwkBCQMECwQDBAsFCgULBwoFCgcCCAIHAggBCQEI
BgcCCAIHAggBBAEIAQQFBgoEAQQKBAEIAggBCAILBwsFAgULBQIJAwkCCQMIBAsGCwQDCQMEAwkC
CgIJBwQDCQMEAwkCBQIJAgUGAwQHBAMJAgkDCQIFBgUCBgsEAwQLBAMJAgkDCQIKBQsHCwUCCQIF
AgkDCAMJBAoGCgQBCAEEAQgCCwIIAgcGBwIIAQgCCAEEBQQBBQoHAgcKBwIIAQgCCAEJAQkDBAMJ
AwQLBQsECwUKAQgDCAEECgQBBAoHCwcKBwkFCQcACwAHAAsBCgELAQYFBgELAAsBCwAHBAcABAkG
AQYJBgELAAsBCwAIAwAHCQcABwkGAQYJBgECAQIFCwUCBQsEAwQLBAMAAAsCCwAHCQcABwkGCgYJ
AAgCBwIIAgcKBAoHCgQJBwgFAAUIBQAKAwoACgMLBggECAYDCgMGAwoACQAKAAUEBQAKAwoACgMG
BwYDAgoABQAKAAUIBggFCAYLAgkACQIFCwUCBQsECAQLAgMGCAYDBggFAAUIBQABAAEECgQBBAoH
AgcKBwIDAwsBBgELAQYJBwkGCQcIAwoBCgMGCAYDBggFCQUI
""",
)

# static const char tiling7_1[16][9]
TILING7_1 = (
    (16, 9),
    """
CQUECgECCAMACwcGCAMACgECAwAIBQQJBwYLCAQHCQABCwIDCgYFCwIDCQABAAEJBgUKBAcIAQIK
BwYLBQQJAgMLBAcIBgUKCwMCCAcECgUGCgIBCwYHCQQFCQEACgUGCAcEBQYKAwILAQAJBwQIAQAJ
AwILCAADCQQFCwYHBgcLAAMIAgEKBAUJAgEKAAMI
""",
)

# static const char tiling7_2[16][3][15]
TILING7_2 = (
    (16, 3, 15),
    """
AQIKAwQIBAMFAAUDBQAJAwAICQEEAgQBBAIFCgUCCQUEAAoBCgAICggCAwIIAwAIAQYKBgEHAgcB
BwILAQIKCwMGAAYDBgAHCAcACwcGAggDCAIKCAoAAQAKCQUECwMGAAYDBgAHCAcACwcGAwQIBAMF
AAUDBQAJAwAIBAkHCwcJBQsJCwUGAAEJAgcLBwIEAwQCBAMIAgMLCAAHAQcABwEECQQBCAQHAwkA
CQMLCQsBAgELAgMLAAUJBQAGAQYABgEKAAEJCgIFAwUCBQMGCwYDBgUKAQsCCwEJCwkDAAMJBgUK
CAAHAQcABwEECQQBCAQHAAUJBQAGAQYABgEKAAEJBQoECAQKBggKCAYHCwcGCQEEAgQBBAIFCgUC
CQUEAQYKBgEHAgcBBwILAQIKBgsFCQULBwkLCQcECAQHCgIFAwUCBQMGCwYDBgUKAgcLBwIEAwQC
BAMIAgMLBwgGCgYIBAoICgQFBwQIBQIKAgUDBgMFAwYLCgUGCwcCBAIHAgQDCAMECwMCBggHCAYK
CAoEBQQKBgcLBAEJAQQCBQIEAgUKBAUJCgYBBwEGAQcCCwIHCgIBBQsGCwUJCwkHBAcJCgUGBwAI
AAcBBAEHAQQJBwQICQUABgAFAAYBCgEGCQEABAoFCgQICggGBwYICwMCCQUABgAFAAYBCgEGCQEA
BQIKAgUDBgMFAwYLCgUGAgsBCQELAwkLCQMACQEACwcCBAIHAgQDCAMECwMCBwAIAAcBBAEHAQQJ
BwQIAAkDCwMJAQsJCwECBAUJBgMLAwYABwAGAAcIBgcLCAQDBQMEAwUACQAFCAADBwkECQcLCQsF
BgULCAADCgYBBwEGAQcCCwIHCgIBBgMLAwYABwAGAAcIBgcLAwgCCgIIAAoICgABCgIBCAQDBQME
AwUACQAFCAADBAEJAQQCBQIEAgUKBAUJAQoACAAKAggKCAID
""",
)

# static const char tiling7_3[16][3][27]
TILING7_3 = (
    (16, 3, 27),
    """
DAIKDAoFDAUEDAQIDAgDDAMADAAJDAkBDAECDAUEDAQIDAgDDAMCDAIKDAoBDAEADAAJDAkFBQQM
CgUMAgoMAwIMCAMMAAgMAQAMCQEMBAkMDAAIDAgHDAcGDAYKDAoBDAECDAILDAsDDAMADAcGDAYK
DAoBDAEADAAIDAgDDAMCDAILDAsHBwYMCAcMAAgMAQAMCgEMAgoMAwIMCwMMBgsMCQUMAAkMAwAM
CwMMBgsMBwYMCAcMBAgMBQQMAwAMCwMMBgsMBQYMCQUMBAkMBwQMCAcMAAgMDAMADAAJDAkFDAUG
DAYLDAsHDAcEDAQIDAgDDAEJDAkEDAQHDAcLDAsCDAIDDAMIDAgADAABDAQHDAcLDAsCDAIBDAEJ
DAkADAADDAMIDAgEBAcMCQQMAQkMAgEMCwIMAwsMAAMMCAAMBwgMDAMLDAsGDAYFDAUJDAkADAAB
DAEKDAoCDAIDDAYFDAUJDAkADAADDAMLDAsCDAIBDAEKDAoGBgUMCwYMAwsMAAMMCQAMAQkMAgEM
CgIMBQoMCgYMAQoMAAEMCAAMBwgMBAcMCQQMBQkMBgUMAAEMCAAMBwgMBgcMCgYMBQoMBAUMCQQM
AQkMDAABDAEKDAoGDAYHDAcIDAgEDAQFDAUJDAkACwcMAgsMAQIMCQEMBAkMBQQMCgUMBgoMBwYM
AQIMCQEMBAkMBwQMCwcMBgsMBQYMCgUMAgoMDAECDAILDAsHDAcEDAQJDAkFDAUGDAYKDAoBCAQM
AwgMAgMMCgIMBQoMBgUMCwYMBwsMBAcMAgMMCgIMBQoMBAUMCAQMBwgMBgcMCwYMAwsMDAIDDAMI
DAgEDAQFDAUKDAoGDAYHDAcLDAsCDAQIDAgDDAMCDAIKDAoFDAUGDAYLDAsHDAcEDAMCDAIKDAoF
DAUEDAQIDAgHDAcGDAYLDAsDAwIMCAMMBAgMBQQMCgUMBgoMBwYMCwcMAgsMDAcLDAsCDAIBDAEJ
DAkEDAQFDAUKDAoGDAYHDAIBDAEJDAkEDAQHDAcLDAsGDAYFDAUKDAoCAgEMCwIMBwsMBAcMCQQM
BQkMBgUMCgYMAQoMDAYKDAoBDAEADAAIDAgHDAcEDAQJDAkFDAUGDAEADAAIDAgHDAcGDAYKDAoF
DAUEDAQJDAkBAQAMCgEMBgoMBwYMCAcMBAgMBQQMCQUMAAkMCwMMBgsMBQYMCQUMAAkMAQAMCgEM
AgoMAwIMBQYMCQUMAAkMAwAMCwMMAgsMAQIMCgEMBgoMDAUGDAYLDAsDDAMADAAJDAkBDAECDAIK
DAoFCQEMBAkMBwQMCwcMAgsMAwIMCAMMAAgMAQAMBwQMCwcMAgsMAQIMCQEMAAkMAwAMCAMMBAgM
DAcEDAQJDAkBDAECDAILDAsDDAMADAAIDAgHDAUJDAkADAADDAMLDAsGDAYHDAcIDAgEDAQFDAAD
DAMLDAsGDAYFDAUJDAkEDAQHDAcIDAgAAAMMCQAMBQkMBgUMCwYMBwsMBAcMCAQMAwgMCAAMBwgM
BgcMCgYMAQoMAgEMCwIMAwsMAAMMBgcMCgYMAQoMAAEMCAAMAwgMAgMMCwIMBwsMDAYHDAcIDAgA
DAABDAEKDAoCDAIDDAMLDAsGCgIMBQoMBAUMCAQMAwgMAAMMCQAMAQkMAgEMBAUMCAQMAwgMAgMM
CgIMAQoMAAEMCQAMBQkMDAQFDAUKDAoCDAIDDAMIDAgADAABDAEJDAkE
""",
)

# static const char tiling7_4_1[16][15]
TILING7_4_1 = (
    (16, 15),
    """
AwQIBAMKAgoDBAoFCQEAAQYKBgEIAAgBBggHCwMCCwMGCQYDBgkFAAkDBwQIAgcLBwIJAQkCBwkE
CAADAAUJBQALAwsABQsGCgIBCAAHCgcABwoGAQoABAUJCQEECwQBBAsHAgsBBQYKCgIFCAUCBQgE
AwgCBgcLBQIKAgUIBAgFAggDCwcGBAEJAQQLBwsEAQsCCgYFBwAIAAcKBgoHAAoBCQUECQUACwAF
AAsDBgsFAQIKCwcCCQIHAgkBBAkHAwAIBgMLAwYJBQkGAwkACAQHCgYBCAEGAQgABwgGAgMLCAQD
CgMEAwoCBQoEAAEJ
""",
)

# static const char tiling7_4_2[16][27]
TILING7_4_2 = (
    (16, 27),
    """
CQQIBAkFCgUJAQoJCgECAAIBAgADCAMACQgACwYKBgsHCAcLAwgLCAMAAgADAAIBCgECCwoCCwMI
AAgDCAAJCAkEBQQJBAUHBgcFBwYLBwsICAcLBwgECQQIAAkICQABAwEAAQMCCwIDCAsDCgUJBQoG
CwYKAgsKCwIDAQMCAwEACQABCgkBCAAJAQkACQEKCQoFBgUKBQYEBwQGBAcIBAgJCQEKAgoBCgIL
CgsGBwYLBgcFBAUHBQQJBQkKCgILAwsCCwMICwgHBAcIBwQGBQYEBgUKBgoLCwIKAgsDCAMLBwgL
CAcEBgQHBAYFCgUGCwoGCgEJAQoCCwIKBgsKCwYHBQcGBwUECQQFCgkFCQAIAAkBCgEJBQoJCgUG
BAYFBgQHCAcECQgECQUKBgoFCgYLCgsCAwILAgMBAAEDAQAJAQkKCwcIBAgHCAQJCAkAAQAJAAED
AgMBAwILAwsICAMLAwgACQAIBAkICQQFBwUEBQcGCwYHCAsHCgYLBwsGCwcICwgDAAMIAwACAQIA
AgEKAgoLCAQJBQkECQUKCQoBAgEKAQIAAwACAAMIAAgJ
""",
)

# static const char tiling8[6][6]
TILING8 = (
    (6, 6),
    """
CQgKCggLAQUDAwUHAAQCBAYCAAIEBAIGAQMFAwcFCQoICgsI
""",
)

# static const char tiling9[8][12]
TILING9 = (
    (8, 12),
    """
AgoFAwIFAwUEAwQIBAcLCQQLCQsCCQIBCgcGAQcKAQgHAQAIAwYLAAYDAAUGAAkFAwsGAAMGAAYF
AAUJCgYHAQoHAQcIAQgABAsHCQsECQILCQECAgUKAwUCAwQFAwgE
""",
)

# static const char tiling10_1_1[6][12]
TILING10_1_1 = (
    (6, 12),
    """
BQoHCwcKCAEJAQgDAQIFBgUCBAMAAwQHCwAIAAsCBAkGCgYJCQAKAgoABggECAYLBwIDAgcGAAEE
BQQBBwkFCQcICgELAwsB
""",
)

# static const char tiling10_1_1_[6][12]
TILING10_1_1_ = (
    (6, 12),
    """
BQkHCAcJCwEKAQsDAwIHBgcCBAEAAQQFCgAJAAoCBAgGCwYICAALAgsABgkECQYKBQIBAgUGAAME
BwQDBwoFCgcLCQEIAwgB
""",
)

# static const char tiling10_1_2[6][24]
TILING10_1_2 = (
    (6, 24),
    """
AwsHAwcICQgHBQkHCQUKCQoBAwEKCwMKBwYFBwUEAAQFAQAFAAECAAIDBwMCBgcCCwIKBgsKCwYE
CwQIAAgECQAEAAkKAAoCCwIKCwoGBAYKCQQKBAkABAAICwgAAgsABwYFBAcFBwQABwADAgMAAQIA
AgEFAgUGBwgDCwcDBwsKBwoFCQUKAQkKCQEDCQMI
""",
)

# static const char tiling10_2[6][24]
TILING10_2 = (
    (6, 24),
    """
DAUJDAkIDAgDDAMBDAEKDAoLDAsHDAcFDAEADAAEDAQHDAcDDAMCDAIGDAYFDAUBBAgMBgQMCgYM
CQoMAAkMAgAMCwIMCAsMDAkEDAQGDAYLDAsIDAgADAACDAIKDAoJAAMMBAAMBQQMAQUMAgEMBgIM
BwYMAwcMCgUMCwoMAwsMAQMMCQEMCAkMBwgMBQcM
""",
)

# static const char tiling10_2_[6][24]
TILING10_2_ = (
    (6, 24),
    """
CAcMCQgMAQkMAwEMCwMMCgsMBQoMBwUMBAUMAAQMAwAMBwMMBgcMAgYMAQIMBQEMDAsGDAYEDAQJ
DAkKDAoCDAIADAAIDAgLBgoMBAYMCAQMCwgMAgsMAAIMCQAMCgkMDAcEDAQADAABDAEFDAUGDAYC
DAIDDAMHDAcLDAsKDAoBDAEDDAMIDAgJDAkFDAUH
""",
)

# static const char tiling11[12][12]
TILING11 = (
    (12, 12),
    """
AgoJAgkHAgcDBwkEAQYCAQgGAQkICAcGCAMBCAEGCAYEBgEKAAgLAAsFAAUBBQsGCQUHCQcCCQIA
AgcLBQAEBQsABQoLCwMABQQABQALBQsKCwADCQcFCQIHCQACAgsHAAsIAAULAAEFBQYLCAEDCAYB
CAQGBgoBAQIGAQYIAQgJCAYHAgkKAgcJAgMHBwQJ
""",
)

# static const char tiling12_1_1[24][12]
TILING12_1_1 = (
    (24, 12),
    """
BwYLCgMCAwoICQgKBgUKCQIBAgkLCAsJCgYFBwkECQcBAwEHBwYLBAgFAwUIBQMBBQQJCAEAAQgK
CwoIAQIKAAkDBQMJAwUHCgECAAsDCwAGBAYACAMAAgkBCQIEBgQCAwAIAgsBBwELAQcFBgUKBwsE
AgQLBAIACQUEBggHCAYAAgAGCAMABwQLCQsECwkKBAcICwADAAsJCgkLBAcIBQkGAAYJBgACCwcG
BAoFCgQCAAIECwIDAQgACAEHBQcBAAEJAwgCBAIIAgQGAgMLAQoABgAKAAYECQABAwoCCgMFBwUD
CQABBAUICggFCAoLCAQHBQsGCwUDAQMFBQQJBgoHAQcKBwEDCgECBQYJCwkGCQsICwIDBgcKCAoH
CggJ
""",
)

# static const char tiling12_1_1_[24][12]
TILING12_1_1_ = (
    (24, 12),
    """
AwILCgcGBwoICQgKAgEKCQYFBgkLCAsJCQQFBwoGCgcBAwEHBwQIBgsFAwULBQMBAQAJCAUEBQgK
CwoIAQAJAgoDBQMKAwUHCwMCAAoBCgAGBAYACQEAAggDCAIEBgQCAwILAAgBBwEIAQcFBgcLBQoE
AgQKBAIACAcEBgkFCQYAAgAGCAcEAwALCQsACwkKAAMICwQHBAsJCgkLBAUJBwgGAAYIBgACCgUG
BAsHCwQCAAIECAADAQsCCwEHBQcBAAMIAQkCBAIJAgQGAgEKAwsABgALAAYECgIBAwkACQMFBwUD
CQQFAAEICggBCAoLCwYHBQgECAUDAQMFBQYKBAkHAQcJBwEDCgUGAQIJCwkCCQsICwYHAgMKCAoD
CggJ
""",
)

# static const char tiling12_1_2[24][24]
TILING12_1_2 = (
    (24, 24),
    """
BwMLAwcICQgHBgkHCQYKAgoGCwIGAgsDBgIKAgYLCAsGBQgGCAUJAQkFCgEFAQoCCgkFCQoBAwEK
BgMKAwYHBAcGBQQGBAUJBwgLAwsICwMBCwEGBQYBBgUEBgQHCAcEBQEJAQUKCwoFBAsFCwQIAAgE
CQAEAAkBAQkKBQoJCgUHCgcCAwIHAgMAAgABCQEACgsCCwoGBAYKAQQKBAEAAwABAgMBAwILCAkA
CQgEBgQIAwYIBgMCAQIDAAEDAQAJAwsIBwgLCAcFCAUAAQAFAAECAAIDCwMCBgsKAgoLCgIACgAF
BAUABQQHBQcGCwYHCQgECAkAAgAJBQIJAgUGBwYFBAcFBwQICAQACQAEAAkKAAoDCwMKAwsHAwcI
BAgHBAAIAAQJCgkEBwoECgcLAwsHCAMHAwgABAkIAAgJCAACCAIHBgcCBwYFBwUECQQFCwoGCgsC
AAILBwALAAcEBQQHBgUHBQYKCwgDCAsHBQcLAgULBQIBAAECAwACAAMIAAgJBAkICQQGCQYBAgEG
AQIDAQMACAADAgoLBgsKCwYECwQDAAMEAwABAwECCgIBCQoBCgkFBwUJAAcJBwADAgMAAQIAAgEK
CQUBCgEFAQoLAQsACAALAAgEAAQJBQkECAsHCwgDAQMIBAEIAQQFBgUEBwYEBgcLBQoJAQkKCQED
CQMEBwQDBAcGBAYFCgUGCgYCCwIGAgsIAggBCQEIAQkFAQUKBgoFCwcDCAMHAwgJAwkCCgIJAgoG
AgYLBwsG
""",
)

# static const char tiling12_2[24][24]
TILING12_2 = (
    (24, 24),
    """
CQgMCgkMAgoMAwIMCwMMBgsMBwYMCAcMCAsMCQgMAQkMAgEMCgIMBQoMBgUMCwYMAwEMBwMMBAcM
CQQMBQkMBgUMCgYMAQoMDAMBDAEFDAUGDAYLDAsHDAcEDAQIDAgDCwoMCAsMAAgMAQAMCQEMBAkM
BQQMCgUMDAUHDAcDDAMCDAIKDAoBDAEADAAJDAkFBAYMAAQMAQAMCgEMAgoMAwIMCwMMBgsMBgQM
AgYMAwIMCAMMAAgMAQAMCQEMBAkMDAcFDAUBDAEADAAIDAgDDAMCDAILDAsHDAIADAAEDAQFDAUK
DAoGDAYHDAcLDAsCAgAMBgIMBwYMCAcMBAgMBQQMCQUMAAkMDAkKDAoLDAsHDAcEDAQIDAgDDAMA
DAAJCgkMCwoMBwsMBAcMCAQMAwgMAAMMCQAMDAACDAIGDAYHDAcIDAgEDAQFDAUJDAkAAAIMBAAM
BQQMCgUMBgoMBwYMCwcMAgsMBQcMAQUMAAEMCAAMAwgMAgMMCwIMBwsMDAQGDAYCDAIDDAMIDAgA
DAABDAEJDAkEDAYEDAQADAABDAEKDAoCDAIDDAMLDAsGBwUMAwcMAgMMCgIMAQoMAAEMCQAMBQkM
DAoLDAsIDAgADAABDAEJDAkEDAQFDAUKAQMMBQEMBgUMCwYMBwsMBAcMCAQMAwgMDAEDDAMHDAcE
DAQJDAkFDAUGDAYKDAoBDAsIDAgJDAkBDAECDAIKDAoFDAUGDAYLDAgJDAkKDAoCDAIDDAMLDAsG
DAYHDAcI
""",
)

# static const char tiling12_2_[24][24]
TILING12_2_ = (
    (24, 24),
    """
DAILDAsHDAcGDAYKDAoJDAkIDAgDDAMCDAEKDAoGDAYFDAUJDAkIDAgLDAsCDAIBDAQFDAUKDAoG
DAYHDAcDDAMBDAEJDAkEBwYMCAcMBAgMBQQMAQUMAwEMCwMMBgsMDAAJDAkFDAUEDAQIDAgLDAsK
DAoBDAEAAQIMCQEMAAkMAwAMBwMMBQcMCgUMAgoMDAECDAILDAsDDAMADAAEDAQGDAYKDAoBDAMA
DAAJDAkBDAECDAIGDAYEDAQIDAgDAwAMCwMMAgsMAQIMBQEMBwUMCAcMAAgMBgUMCwYMBwsMBAcM
AAQMAgAMCgIMBQoMDAcEDAQJDAkFDAUGDAYCDAIADAAIDAgHCAcMAAgMAwAMCwMMCgsMCQoMBAkM
BwQMDAcIDAgADAADDAMLDAsKDAoJDAkEDAQHBAcMCQQMBQkMBgUMAgYMAAIMCAAMBwgMDAUGDAYL
DAsHDAcEDAQADAACDAIKDAoFDAADDAMLDAsCDAIBDAEFDAUHDAcIDAgAAAMMCQAMAQkMAgEMBgIM
BAYMCAQMAwgMAgEMCwIMAwsMAAMMBAAMBgQMCgYMAQoMDAIBDAEJDAkADAADDAMHDAcFDAUKDAoC
CQAMBQkMBAUMCAQMCwgMCgsMAQoMAAEMDAYHDAcIDAgEDAQFDAUBDAEDDAMLDAsGBQQMCgUMBgoM
BwYMAwcMAQMMCQEMBAkMCgEMBgoMBQYMCQUMCAkMCwgMAgsMAQIMCwIMBwsMBgcMCgYMCQoMCAkM
AwgMAgMM
""",
)

# static const char tiling13_1[2][12]
TILING13_1 = (
    (2, 12),
    """
CwcGAQIKCAMACQUECAQHAgMLCQABCgYF
""",
)

# static const char tiling13_1_[2][12]
TILING13_1_ = (
    (2, 12),
    """
BwQICwMCAQAJBQYKBgcLCgIBAAMIBAUJ
""",
)

# static const char tiling13_2[2][6][18]
TILING13_2 = (
    (2, 6, 18),
    """
AQIKCwcGAwQIBAMFAAUDBQAJCAMACwcGCQEEAgQBBAIFCgUCCQUECAMAAQYKBgEHAgcBBwILCQUE
AQIKCwMGAAYDBgAHCAcACQUECwcGAAoBCgAICggCAwIIAQIKAwAIBAkHCwcJBQsJCwUGAgMLCAQH
AAUJBQAGAQYABgEKCQABCAQHCgIFAwUCBQMGCwYDBgUKCQABAgcLBwIEAwQCBAMIBgUKAgMLCAAH
AQcABwEECQQBBgUKCAQHAQsCCwEJCwkDAAMJAgMLAAEJBQoECAQKBggKCAYH
""",
)

# static const char tiling13_2_[2][6][18]
TILING13_2_ = (
    (2, 6, 18),
    """
CgUGCwMCBwAIAAcBBAEHAQQJCwMCBwQICQUABgAFAAYBCgEGAQAJBwQIBQIKAgUDBgMFAwYLCgUG
AQAJCwcCBAIHAgQDCAMECgUGBwQIAgsBCQELAwkLCQMACwMCCQEABAoFCgQICggGBwYIBgcLCAAD
BAEJAQQCBQIEAgUKCAADBAUJCgYBBwEGAQcCCwIHAgEKBAUJBgMLAwYABwAGAAcIBgcLAgEKCAQD
BQMEAwUACQAFBgcLBAUJAwgCCgIIAAoICgABCAADCgIBBQsGCwUJCwkHBAcJ
""",
)

# static const char tiling13_3[2][12][30]
TILING13_3 = (
    (2, 12, 30),
    """
CwcGDAIKDAoFDAUEDAQIDAgDDAMADAAJDAkBDAECAQIKCQUMAAkMAwAMCwMMBgsMBwYMCAcMBAgM
BQQMCwcGDAUEDAQIDAgDDAMCDAIKDAoBDAEADAAJDAkFAQIKDAMADAAJDAkFDAUGDAYLDAsHDAcE
DAQIDAgDCAMACwcMAgsMAQIMCQEMBAkMBQQMCgUMBgoMBwYMCwcGBQQMCgUMAgoMAwIMCAMMAAgM
AQAMCQEMBAkMCAMAAQIMCQEMBAkMBwQMCwcMBgsMBQYMCgUMAgoMCQUEDAAIDAgHDAcGDAYKDAoB
DAECDAILDAsDDAMACQUEDAcGDAYKDAoBDAEADAAIDAgDDAMCDAILDAsHCAMADAECDAILDAsHDAcE
DAQJDAkFDAUGDAYKDAoBCQUEBwYMCAcMAAgMAQAMCgEMAgoMAwIMCwMMBgsMAQIKAwAMCwMMBgsM
BQYMCQUMBAkMBwQMCAcMAAgMCAQHDAMLDAsGDAYFDAUJDAkADAABDAEKDAoCDAIDAgMLCgYMAQoM
AAEMCAAMBwgMBAcMCQQMBQkMBgUMCAQHDAYFDAUJDAkADAADDAMLDAsCDAIBDAEKDAoGAgMLDAAB
DAEKDAoGDAYHDAcIDAgEDAQFDAUJDAkAAAEJCAQMAwgMAgMMCgIMBQoMBgUMCwYMBwsMBAcMCAQH
BgUMCwYMAwsMAAMMCQAMAQkMAgEMCgIMBQoMCQABAgMMCgIMBQoMBAUMCAQMBwgMBgcMCwYMAwsM
BgUKDAEJDAkEDAQHDAcLDAsCDAIDDAMIDAgADAABBgUKDAQHDAcLDAsCDAIBDAEJDAkADAADDAMI
DAgECQABDAIDDAMIDAgEDAQFDAUKDAoGDAYHDAcLDAsCBgUKBAcMCQQMAQkMAgEMCwIMAwsMAAMM
CAAMBwgMAgMLAAEMCAAMBwgMBgcMCgYMBQoMBAUMCQQMAQkM
""",
)

# static const char tiling13_3_[2][12][30]
TILING13_3_ = (
    (2, 12, 30),
    """
AwILCAcMAAgMAQAMCgEMBgoMBQYMCQUMBAkMBwQMBQYKDAILDAsHDAcEDAQJDAkBDAEADAAIDAgD
DAMCCgUGDAcEDAQJDAkBDAECDAILDAsDDAMADAAIDAgHCwMCDAEADAAIDAgHDAcGDAYKDAoFDAUE
DAQJDAkBBwQICwMMBgsMBQYMCQUMAAkMAQAMCgEMAgoMAwIMBwQIBQYMCQUMAAkMAwAMCwMMAgsM
AQIMCgEMBgoMCwMCAQAMCgEMBgoMBwYMCAcMBAgMBQQMCQUMAAkMAQAJDAQIDAgDDAMCDAIKDAoF
DAUGDAYLDAsHDAcEBwQIDAUGDAYLDAsDDAMADAAJDAkBDAECDAIKDAoFAQAJDAMCDAIKDAoFDAUE
DAQIDAgHDAcGDAYLDAsDCgUGBwQMCwcMAgsMAQIMCQEMAAkMAwAMCAMMBAgMCQEAAwIMCAMMBAgM
BQQMCgUMBgoMBwYMCwcMAgsMAAMICQQMAQkMAgEMCwIMBwsMBgcMCgYMBQoMBAUMCwYHDAMIDAgE
DAQFDAUKDAoCDAIBDAEJDAkADAADBgcLDAQFDAUKDAoCDAIDDAMIDAgADAABDAEJDAkECAADDAIB
DAEJDAkEDAQHDAcLDAsGDAYFDAUKDAoCBAUJCAAMBwgMBgcMCgYMAQoMAgEMCwIMAwsMAAMMBAUJ
BgcMCgYMAQoMAAEMCAAMAwgMAgMMCwIMBwsMCAADAgEMCwIMBwsMBAcMCQQMBQkMBgUMCgYMAQoM
AgEKDAUJDAkADAADDAMLDAsGDAYHDAcIDAgEDAQFBAUJDAYHDAcIDAgADAABDAEKDAoCDAIDDAML
DAsGAgEKDAADDAMLDAsGDAYFDAUJDAkEDAQHDAcIDAgABgcLBAUMCAQMAwgMAgMMCgIMAQoMAAEM
CQAMBQkMCgIBAAMMCQAMBQkMBgUMCwYMBwsMBAcMCAQMAwgM
""",
)

# static const char tiling13_4[2][4][36]
TILING13_4 = (
    (2, 4, 36),
    """
DAIKDAoFDAUGDAYLDAsHDAcEDAQIDAgDDAMADAAJDAkBDAECCwMMBgsMBwYMCAcMBAgMBQQMCQUM
AAkMAQAMCgEMAgoMAwIMCQEMBAkMBQQMCgUMBgoMBwYMCwcMAgsMAwIMCAMMAAgMAQAMDAAIDAgH
DAcEDAQJDAkFDAUGDAYKDAoBDAECDAILDAsDDAMADAMLDAsGDAYHDAcIDAgEDAQFDAUJDAkADAAB
DAEKDAoCDAIDCAAMBwgMBAcMCQQMBQkMBgUMCgYMAQoMAgEMCwIMAwsMAAMMCgIMBQoMBgUMCwYM
BwsMBAcMCAQMAwgMAAMMCQAMAQkMAgEMDAEJDAkEDAQFDAUKDAoGDAYHDAcLDAsCDAIDDAMIDAgA
DAAB
""",
)

# static const char tiling13_5_1[2][4][18]
TILING13_5_1 = (
    (2, 4, 18),
    """
BwYLAQAJCgMCAwoFAwUIBAgFAQIKBwQIAwALBgsACQYABgkFAwAIBQYKAQIJBAkCCwQCBAsHBQQJ
AwILCAEAAQgHAQcKBgoHBAcIAgEKCwADAAsGAAYJBQkGAgMLBAUJAAEIBwgBCgcBBwoGAAEJBgcL
AgMKBQoDCAUDBQgEBgUKAAMICQIBAgkEAgQLBwsE
""",
)

# static const char tiling13_5_2[2][4][30]
TILING13_5_2 = (
    (2, 4, 30),
    """
AQAJBwQIBwgDBwMLAgsDCwIKCwoGBQYKBgUHBAcFBwQICwMCBgsCCgYCBgoFCQUKAQkKCQEAAgAB
AAIDBQYKCQEABAkACAQABAgHCwcIAwsICwMCAAIDAgABAwILBQYKBQoBBQEJAAkBCQAICQgEBAgH
BAcFBgUHAgEKBAUJBAkABAAIAwgACAMLCAsHBgcLBwYEBQQGBAUJCAADBwgDCwcDBwsGCgYLAgoL
CgIBAwECAQMABgcLCgIBBQoBCQUBBQkECAQJAAgJCAADAQMAAwECAAMIBgcLBgsCBgIKAQoCCgEJ
CgkFBQkEBQQGBwYE
""",
)

# static const char tiling14[12][12]
TILING14 = (
    (12, 12),
    """
BQkIBQgCBQIGAwIIAgEFAgUIAggLBAgFCQQGCQYDCQMBCwMGAQsKAQQLAQAEBwsECAIACAUCCAcF
CgIFAAcDAAoHAAkKBgcKAAMHAAcKAAoJBgoHCAACCAIFCAUHCgUCAQoLAQsEAQQABwQLCQYECQMG
CQEDCwYDAgUBAggFAgsIBAUIBQgJBQIIBQYCAwgC
""",
)

# static const char test3[24]
TEST3 = (
    (24,),
    """
BQEEBQECAgMEAwYG+vr9/P3+/v/7/P/7
""",
)

# static const char test4[8]
TEST4 = (
    (8,),
    """
BwcHB/n5+fk=
""",
)

# static const char test6[48][3]
TEST6 = (
    (48, 3),
    """
AgcKBAcLBQcBBQcDAQcJAwcKBgcFAQcIBAcIAQcIAwcLBQcCBQcAAQcJBgcGAgcJBAcIAgcJAgcK
BgcHAwcKBAcLAwcLBgcE+vkE/fkL/PkL/fkK+vkH/vkK/vkJ/PkI/vkJ+vkG//kJ+/kA+/kC/fkL
//kI/PkI//kI+vkF/fkK//kJ+/kD+/kB/PkL/vkK
""",
)

# static const char test7[16][5]
TEST7 = (
    (16, 5),
    """
AQIFBwEDBAUHAwQBBgcEBAEFBwACAwUHAgECBgcFAgMGBwYDBAYHB/38+vkH/v36+Qb//vr5Bf79
+/kC/P/7+QD8//r5BP38+/kD//77+QE=
""",
)

# static const char test10[6][3]
TEST10 = (
    (6, 3),
    """
AgQHBQYHAQMHAQMHBQYHAgQH
""",
)

# static const char test12[24][4]
TEST12 = (
    (24, 4),
    """
BAMHCwMCBwoCBgcFBgQHBwIBBwkFAgcBBQMHAgUBBwAFBAcDBgMHBgEGBwQBBAcIBAEHCAYBBwQD
BgcGBAUHAwEFBwADBQcCAgUHAQECBwkEBgcHBgIHBQIDBwoDBAcL
""",
)

# static const char test13[2][7]
TEST13 = (
    (2, 7),
    """
AQIDBAUGBwIDBAEFBgc=
""",
)

# static const char subconfig13[64]
SUBCONFIG13 = (
    (64,),
    """
AAECBwP/C/8ECP//Dv///wUJDBcP/xUmERT/JBohHiwGCg0TEP8ZJRIY/yMWIB0r////Iv//HCr/
H/8pGygnLQ==
""",
)
# fmt: on


def _decode(table) -> np.ndarray:
    shape, text = table
    return np.frombuffer(base64.decodebytes(text.encode("ascii")), dtype=np.int8).reshape(shape)


#: Corner offsets (x, y, z) of Lewiner's corner numbering.
CORNER_OFFSETS = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], dtype=np.int64
)
#: The two corners of each of the 12 cube edges.
EDGE_CORNERS = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]], dtype=np.int64
)
#: Corners A, B, C, D (in cyclic order) of the six faces of Lewiner's face test.
FACE_CORNERS = np.array(
    [[0, 4, 5, 1], [1, 5, 6, 2], [2, 6, 7, 3], [3, 7, 4, 0], [0, 3, 2, 1], [4, 7, 6, 5]], dtype=np.int64
)

#: Interior test kinds of an entry.
NO_TEST, TEST_AB, TEST_EDGE = 0, 1, 2


class ResolvedTables(NamedTuple):
    """Lewiner's case logic as flat arrays (see the module docstring).

    Cubes: ``n_faces[c]``, ``faces[c, :n]`` are the signed face codes tested
    for cube index ``c``, in the order that makes bit ``i`` of the outcome
    key; ``entry_base[c] + key`` is the entry for that outcome.

    Entries: ``tile_a`` and, when ``kind != NO_TEST``, ``tile_b`` with the
    interior test that picks between them (True picks A): ``edge`` is its
    reference edge for ``TEST_EDGE``, ``s`` its sign.

    Tiles: ``tile_n[t]`` triangles from row ``tile_off[t]`` of ``tris``,
    whose entries are vertex labels: 0-11 the cube's edges, 12 Lewiner's
    centre vertex (``tile_center[t]``), 13 and up the ``tile_n_split[t]``
    vertices from rows ``tile_split_off[t]`` on of ``splits`` (see
    :func:`split_face_chords`). Triangles are wound so that, in Lewiner's
    (x, y, z) cube frame, the normals point away from the above-iso region.
    """

    n_faces: np.ndarray
    faces: np.ndarray
    entry_base: np.ndarray
    kind: np.ndarray
    edge: np.ndarray
    s: np.ndarray
    tile_a: np.ndarray
    tile_b: np.ndarray
    tile_off: np.ndarray
    tile_n: np.ndarray
    tile_center: np.ndarray
    tile_split_off: np.ndarray
    tile_n_split: np.ndarray
    tris: np.ndarray
    splits: np.ndarray


#: Edges (0-11) lying on each cube face.
FACE_EDGES = [
    frozenset(e for e, (a, b) in enumerate(EDGE_CORNERS) if a in FACE_CORNERS[f] and b in FACE_CORNERS[f])
    for f in range(6)
]


def _share_face(a: int, b: int) -> bool:
    return a < 12 and b < 12 and any(a in fe and b in fe for fe in FACE_EDGES)


def split_face_chords(tris: list[tuple[int, int, int]]) -> tuple[list[tuple[int, int, int]], list[tuple[int, ...]]]:
    """Split every inner edge of a tiling that joins two vertices of one cube face.

    Such a "chord" lies in the face, so the cube on the other side can have
    the very same edge (Lewiner's tunnel tilings 7.4.2, 10.1.2, 12.1.2,
    13.x often do, and always do on tied 0/1 masks): four triangles on one
    edge, and the mesh is not a manifold. Splitting the chord at a new
    vertex inside the cube removes the edge without changing the tile's
    boundary or topology (one vertex, three edges and two triangles more:
    the Euler characteristic is unchanged). The new vertex ``m`` replaces
    triangles ``(a, b, x)`` and ``(b, a, y)`` by ``(a, m, x), (m, b, x),
    (b, m, y), (m, a, y)``; the engine places it just inside the cube,
    between the chord's midpoint and ``x``, ``y`` and the cube centre.

    Returns the new triangles and, per new vertex (labels 13, 14, ...), its
    ``(a, b, x, y)``.
    """
    tris = [tuple(int(v) for v in t) for t in tris]
    splits: list[tuple[int, ...]] = []
    while True:
        directed = {}
        for i, t in enumerate(tris):
            for k in range(3):
                directed[(t[k], t[(k + 1) % 3])] = i
        chord = next((e for e in sorted(directed) if _share_face(*e) and (e[1], e[0]) in directed), None)
        if chord is None:
            return tris, splits
        a, b = chord
        i1, i2 = directed[(a, b)], directed[(b, a)]
        t1, t2 = tris[i1], tris[i2]
        x = next(v for v in t1 if v not in (a, b))
        y = next(v for v in t2 if v not in (a, b))
        m = 13 + len(splits)
        splits.append((a, b, x, y))
        tris[i1] = (a, m, x)
        tris[i2] = (b, m, y)
        tris.extend([(m, b, x), (m, a, y)])


def _face_codes(case: int, config: int, t: dict) -> list[int]:
    if case == 3:
        return [int(t["TEST3"][config])]
    if case == 6:
        return [int(t["TEST6"][config, 0])]
    if case == 7:
        return [int(v) for v in t["TEST7"][config, :3]]
    if case == 10:
        return [int(v) for v in t["TEST10"][config, :2]]
    if case == 12:
        return [int(v) for v in t["TEST12"][config, :2]]
    if case == 13:
        return [int(v) for v in t["TEST13"][config, :6]]
    return []


def _big_switch(case: int, config: int, bits: int, t: dict):
    """Mirror of Lewiner's switch for face-test outcome ``bits``.

    Returns ``(tile_a, interior)`` where a tile is a flat int8 edge list and
    ``interior`` is None or ``(kind, edge, s, tile_b)``; tile A is used when
    the interior test is True.
    """

    def tile(name, n, *index):
        arr = t[name][(config, *index)]
        return arr[: 3 * n]

    def f(i):
        return bool(bits >> i & 1)

    if case == 1:
        return tile("TILING1", 1), None
    if case == 2:
        return tile("TILING2", 2), None
    if case == 3:
        return (tile("TILING3_2", 4) if f(0) else tile("TILING3_1", 2)), None
    if case == 4:
        return tile("TILING4_1", 2), (TEST_AB, -1, int(t["TEST4"][config]), tile("TILING4_2", 6))
    if case == 5:
        return tile("TILING5", 3), None
    if case == 6:
        if f(0):
            return tile("TILING6_2", 5), None
        interior = (TEST_EDGE, int(t["TEST6"][config, 2]), int(t["TEST6"][config, 1]), tile("TILING6_1_2", 9))
        return tile("TILING6_1_1", 3), interior
    if case == 7:
        sub = bits & 7
        if sub == 0:
            return tile("TILING7_1", 3), None
        if sub in (1, 2, 4):
            return tile("TILING7_2", 5, {1: 0, 2: 1, 4: 2}[sub]), None
        if sub in (3, 5, 6):
            return tile("TILING7_3", 9, {3: 0, 5: 1, 6: 2}[sub]), None
        interior = (TEST_EDGE, int(t["TEST7"][config, 4]), int(t["TEST7"][config, 3]), tile("TILING7_4_1", 5))
        return tile("TILING7_4_2", 9), interior
    if case == 8:
        return tile("TILING8", 2), None
    if case == 9:
        return tile("TILING9", 4), None
    if case in (10, 12):
        c = str(case)
        if f(0):
            return (tile(f"TILING{c}_1_1_", 4) if f(1) else tile(f"TILING{c}_2", 8)), None
        if f(1):
            return tile(f"TILING{c}_2_", 8), None
        test = t[f"TEST{c}"][config]
        if case == 10:
            interior = (TEST_AB, -1, int(test[2]), tile("TILING10_1_2", 8))
        else:
            interior = (TEST_EDGE, int(test[3]), int(test[2]), tile("TILING12_1_2", 8))
        return tile(f"TILING{c}_1_1", 4), interior
    if case == 11:
        return tile("TILING11", 4), None
    if case == 13:
        sub = int(t["SUBCONFIG13"][bits])
        if sub == 0:
            return tile("TILING13_1", 4), None
        if 1 <= sub <= 6:
            return tile("TILING13_2", 6, sub - 1), None
        if 7 <= sub <= 18:
            return tile("TILING13_3", 10, sub - 7), None
        if 19 <= sub <= 22:
            return tile("TILING13_4", 12, sub - 19), None
        if 23 <= sub <= 26:
            k = sub - 23
            edge = int(t["TILING13_5_1"][config, k, 0])
            interior = (TEST_EDGE, edge, int(t["TEST13"][config, 6]), tile("TILING13_5_2", 10, k))
            return tile("TILING13_5_1", 6, k), interior
        if 27 <= sub <= 38:
            return tile("TILING13_3_", 10, sub - 27), None
        if 39 <= sub <= 44:
            return tile("TILING13_2_", 6, sub - 39), None
        if sub == 45:
            return tile("TILING13_1_", 4), None
        # Lewiner's "impossible case 13": face outcomes a trilinear cell
        # cannot produce, but rounding in near-tied saddles might; build a
        # tiling that at least matches the face decisions (no cracks).
        return None, None
    if case == 14:
        return tile("TILING14", 4), None
    raise AssertionError(f"unknown case {case}")


def face_segments(c: int, face: int, saddle_above: bool = True) -> list[tuple[int, int]]:
    """Oriented contour segments of cube index ``c`` on one face.

    Each segment ``(e1, e2)`` joins the vertices on two edges of the face and
    is directed so that the outward face normal crossed with ``e1 -> e2``
    points into the below-iso part of the face: the direction an outward
    wound tiling traverses it (the neighbouring cube sees the face from the
    other side and traverses it the other way). On an ambiguous face
    ``saddle_above`` says whether the two above-iso corners are joined.
    """
    fc = FACE_CORNERS[face]
    state = [c >> int(k) & 1 for k in fc]
    edges = []
    for k in range(4):
        a, b = int(fc[k]), int(fc[(k + 1) % 4])
        edges.append(next(e for e, (x, y) in enumerate(EDGE_CORNERS) if {int(x), int(y)} == {a, b}))
    crossing = [k for k in range(4) if state[k] != state[(k + 1) % 4]]
    if not crossing:
        return []
    if len(crossing) == 2:
        k1, k2 = crossing
        pairs = [(edges[k1], edges[k2])]
    else:
        # Corner k lies between face edges k-1 and k; cut off the corners
        # of the side that is not joined across the saddle.
        cut = 0 if saddle_above else 1
        pairs = [(edges[(k - 1) % 4], edges[k]) for k in range(4) if state[k] == cut]
    mid = CORNER_OFFSETS[EDGE_CORNERS].mean(axis=1)
    normal = 2.0 * (CORNER_OFFSETS[fc].mean(axis=0) - 0.5)
    out = []
    for e1, e2 in pairs:
        p, q = mid[e1], mid[e2]
        below = [CORNER_OFFSETS[int(k)] for k, s in zip(fc, state) if s == 0]
        side = np.dot(np.cross(normal, q - p), np.mean(below, axis=0) - (p + q) / 2)
        if len(crossing) == 4:
            # The centroid of the two below corners is the face centre; use
            # the corner this segment cuts off instead.
            corner = set(map(int, EDGE_CORNERS[e1])) & set(map(int, EDGE_CORNERS[e2]))
            k = corner.pop()
            side = np.dot(np.cross(normal, q - p), CORNER_OFFSETS[k] - (p + q) / 2)
            side = side if (c >> k & 1) == 0 else -side
        out.append((e1, e2) if side > 0 else (e2, e1))
    return out


def _loop_tiling(c: int, saddles: dict[int, bool]) -> list[int]:
    """Fan-triangulate the contour loops on the cube's faces (a disk per loop)."""
    nxt = {}
    for face in range(6):
        for e1, e2 in face_segments(c, face, saddles.get(face, True)):
            nxt[e1] = e2
    tile: list[int] = []
    todo = set(nxt)
    while todo:
        start = min(todo)
        loop = [start]
        while nxt[loop[-1]] != start:
            loop.append(nxt[loop[-1]])
        todo -= set(loop)
        for i in range(1, len(loop) - 1):
            # Stored reversed below, like Lewiner's tiles.
            tile.extend((loop[0], loop[i + 1], loop[i]))
    return tile


@lru_cache(maxsize=1)
def resolved_tables() -> ResolvedTables:
    """The flat tables the marching-cubes kernels read.

    Building them (:func:`build_tables`) takes 0.15-0.3 s of pure Python, too
    much for every start, so they are generated once into the committed
    module :mod:`mcube.stages.mc_resolved` (``python -m
    mcube.stages.mc_tables`` rewrites it; a test checks that it equals a
    fresh build) and only decoded here.
    """
    from . import mc_resolved

    return ResolvedTables(**{name: _unpack(*mc_resolved.TABLES[name]) for name in ResolvedTables._fields})


def _unpack(dtype: str, shape: tuple, text: str) -> np.ndarray:
    raw = zlib.decompress(base64.decodebytes(text.encode("ascii")))
    return np.frombuffer(raw, dtype=np.dtype(dtype)).reshape(shape).copy()


def resolved_source(tables: ResolvedTables) -> str:
    """The text of :mod:`mcube.stages.mc_resolved` holding ``tables``."""
    lines = [
        '"""The resolved MC33 tables (:class:`mcube.stages.mc_tables.ResolvedTables`), generated.',
        "",
        "Written by ``python -m mcube.stages.mc_tables`` from the tables in that module;",
        "do not edit. Each entry is (dtype, shape, zlib-compressed base64 bytes).",
        '"""',
        "# fmt: off",
        "TABLES = {",
    ]
    for name in ResolvedTables._fields:
        a = np.ascontiguousarray(getattr(tables, name))
        text = base64.encodebytes(zlib.compress(a.tobytes(), 9)).decode("ascii")
        lines.append(f'    "{name}": ("{a.dtype.str}", {tuple(a.shape)!r}, """')
        lines.append(text + '"""),')
    lines += ["}", "# fmt: on", ""]
    return "\n".join(lines)


def build_tables() -> ResolvedTables:
    """Build the flat tables from Lewiner's (see :func:`resolved_tables`)."""
    names = [k for k, v in globals().items() if k.isupper() and isinstance(v, tuple) and len(v) == 2]
    t = {k: _decode(globals()[k]) for k in names}
    cases = t["CASES"]
    n_faces = np.zeros(256, np.int8)
    faces = np.zeros((256, 6), np.int8)
    entry_base = np.zeros(256, np.int32)
    entries: list[tuple[int, int, int, int, int]] = []
    tiles: list[tuple[int, int, int, int, int]] = []
    tris: list[tuple[int, int, int]] = []
    splits: list[tuple[int, ...]] = []
    seen: dict[tuple[int, ...], int] = {}

    def add_tile(edges) -> int:
        edges = tuple(int(e) for e in edges)
        if edges in seen:
            return seen[edges]
        # Lewiner's tables wind the other way round from "outward = away
        # from the above-iso region" (negative signed volume): reverse.
        raw = [(edges[i], edges[i + 2], edges[i + 1]) for i in range(0, len(edges), 3)]
        new, sp = split_face_chords(raw)
        tiles.append((len(tris), len(new), int(12 in edges), len(splits), len(sp)))
        tris.extend(new)
        splits.extend(sp)
        seen[edges] = len(tiles) - 1
        return seen[edges]

    empty = add_tile(())
    for c in range(256):
        case, config = int(cases[c, 0]), int(cases[c, 1])
        entry_base[c] = len(entries)
        if case <= 0:
            entries.append((NO_TEST, -1, 0, empty, empty))
            continue
        codes = _face_codes(case, config, t)
        n_faces[c] = len(codes)
        faces[c, : len(codes)] = codes
        for bits in range(1 << len(codes)):
            tile_a, interior = _big_switch(case, config, bits, t)
            if tile_a is None:
                saddles = {abs(code) - 1: bool(bits >> i & 1) == (code > 0) for i, code in enumerate(codes)}
                tile_a = _loop_tiling(c, saddles)
            if interior is None:
                entries.append((NO_TEST, -1, 0, add_tile(tile_a), empty))
            else:
                kind, edge, s, tile_b = interior
                entries.append((kind, edge, s, add_tile(tile_a), add_tile(tile_b)))
    e = np.array(entries, dtype=np.int64)
    tl = np.array(tiles, dtype=np.int64)
    return ResolvedTables(
        n_faces=n_faces,
        faces=faces,
        entry_base=entry_base,
        kind=e[:, 0].astype(np.int8),
        edge=e[:, 1].astype(np.int8),
        s=e[:, 2].astype(np.int8),
        tile_a=e[:, 3].astype(np.int32),
        tile_b=e[:, 4].astype(np.int32),
        tile_off=tl[:, 0].astype(np.int32),
        tile_n=tl[:, 1].astype(np.int32),
        tile_center=tl[:, 2].astype(np.int8),
        tile_split_off=tl[:, 3].astype(np.int32),
        tile_n_split=tl[:, 4].astype(np.int32),
        tris=np.array(tris, dtype=np.int8).reshape(-1, 3),
        splits=np.array(splits, dtype=np.int8).reshape(-1, 4),
    )


if __name__ == "__main__":  # regenerate mc_resolved.py next to this file
    from pathlib import Path

    Path(__file__).with_name("mc_resolved.py").write_text(resolved_source(build_tables()), encoding="utf-8")
