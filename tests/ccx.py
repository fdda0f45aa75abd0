"""Reading CalculiX results in tests (an independent reader, not the exporter's code)."""


def read_frd_displacements(path):
    """Node id -> (ux, uy, uz) from the ASCII DISP block of a CalculiX .frd file."""
    out, lines, i = {}, open(path).read().splitlines(), 0
    while i < len(lines):
        if lines[i].startswith(" -4  DISP"):
            i += 1
            while not lines[i].startswith(" -3"):
                line = lines[i]
                if line.startswith(" -1"):
                    out[int(line[3:13])] = tuple(float(line[13 + 12 * k:25 + 12 * k]) for k in range(3))
                i += 1
        i += 1
    return out
