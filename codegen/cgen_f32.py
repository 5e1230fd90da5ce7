"""Post-processing of CasADi-generated C into firmware-grade kernels.

CasADi's ``casadi_real='float'`` changes only a typedef: literals stay double
(``5.0000000000000000e-01``) and libm calls stay double (``exp``, ``tanh``,
``fabs``), which on a Cortex-M4F links soft-double code (paper-notes, "Facts
about the tools").  This module rewrites the dumped source:

* float kernels: every floating literal gets an ``f`` suffix, every libm call
  is mapped to its ``f`` variant; an unknown libm-looking call is an error
  (never silently left double);
* both precisions: the per-read ``arg[i]? arg[i][j] : 0`` and per-write
  ``if (res[i]!=0)`` null tests are removed (the wrapper always passes every
  pointer), helper functions become ``static``, unused kernel parameters are
  cast to void (-Wextra), and only the parts the wrapper needs are kept:
  the kernel, ``<fn>_work``, ``<fn>_casadi_real_size``/``_int_size``.

The rewrite is textual but checked: :func:`audit` scans the result and
raises if any double literal or double libm call survives in a float kernel.

:data:`TANHF_C` is the float32 tanh the f32 controller kernel calls instead of
newlib's ``tanhf`` (which pulls in ``expm1f``: 808 B of flash and about a third
of the cycles of a step on the Cortex-M4F). Its error against the exact tanh is
measured over every float32 (tests/test_codegen.py) and is the tanh error
constant of the float tolerances (codegen/f32_bound.py ``TANH_F32_ULP``/``TANH_F32_U``).
:data:`EXPM1F_C` is the same for expm1 (newlib's ``expm1f``: 624 B, about 150 cycles),
emitted where the tape has one (the sampled formulation); its bound, measured over every
float32 (tests/test_expm1f.py), is ``EXPM1_F32_ULP``/``EXPM1_F32_U``. Hand-written: newlib's
versions are the only float32 ones at hand, and their size and cost are the point.
"""
from __future__ import annotations

import re

import casadi as ca

#: double libm name -> float variant (C99 <math.h>)
LIBM_F32 = {
    "exp": "expf", "log": "logf", "sqrt": "sqrtf", "tanh": "tanhf", "sinh": "sinhf",
    "cosh": "coshf", "sin": "sinf", "cos": "cosf", "tan": "tanf", "atan": "atanf",
    "atan2": "atan2f", "asin": "asinf", "acos": "acosf", "fabs": "fabsf", "fmin": "fminf",
    "fmax": "fmaxf", "pow": "powf", "floor": "floorf", "ceil": "ceilf", "fmod": "fmodf",
    "erf": "erff", "log1p": "log1pf", "expm1": "expm1f", "copysign": "copysignf",
}

# A C floating literal as CasADi prints it: "1.", "0.5", "5.0000000000000000e-01", "1e-06".
# Integers (array indices, sizes) have neither '.' nor an exponent and are not touched.
_FLOAT_LIT = re.compile(r"(?<![\w.])(\d+\.\d*(?:[eE][+-]?\d+)?|\d+[eE][+-]?\d+)(?![\w.])")
_CALL = re.compile(r"(?<![\w.])([A-Za-z_]\w*)\s*\(")
_NULL_READ = re.compile(r"arg\[(\d+)\]\? arg\[\1\]\[(\d+)\] : 0")
_NULL_WRITE = re.compile(r"if \(res\[(\d+)\]!=0\) ")
# CasADi tests a real for truth ("(c?x:0)", "(!c)"), which -Wfloat-equal rejects.
# "!(c>=0 && c<=0)" is c != 0 exactly, NaN included (NaN is true, as in C).
_TRUTH = re.compile(r"\((a\d+)\?")
_NOT = re.compile(r"\(!(a\d+)\)")
_LOGIC = re.compile(r"\((a\d+)(&&|\|\|)(a\d+)\)")


#: Name of the generated float32 tanh (a static function of piezo_ctrl_f32.c).
TANHF_NAME = "piezo_ctrl_tanhf"

#: The float32 tanh of the f32 controller kernel. Odd by construction (the sign
#: is applied last; every other step sees |x| or x*x), |result| <= 1, NaN in ->
#: NaN out, +-0 and tiny |x| -> x, +-Inf -> +-1. The ranges are told apart on the
#: bit pattern of a = |x| (unsigned compares with immediates the Cortex-M4 encodes
#: directly: 0.75 and 16 are such bit patterns), the exp range first, as one
#: unsigned range test, because it is the longest path (codegen/target/report.py
#: static_bounds):
#:   0.75 <= a < 16:  1 - 2/(e^2a + 1), e^2a = 2^k e^r with k = round(2a/ln 2),
#:                    r = 2a - k ln2 (Cody-Waite, ln2_hi has 16 bits so k*ln2_hi
#:                    is exact), e^r = 1 + r + r^2 Q(r), Q degree 4 (minimax of
#:                    (e^r - 1 - r)/r^2 on |r| <= ln2/2), k in [2, 46]; 2^k is
#:                    added to the exponent field (exact); from a = 9.0109 on the
#:                    result rounds to 1;
#:   a <= 2^-12:      x (tanh x = x(1 - x^2/3 + ...), relative error < 2^-25.6);
#:   a < 0.75:        x + x*s*P(s), s = x^2, P degree 5 (minimax, Lawson, of
#:                    (tanh x - x)/x^3 in s, weighted by x^3/tanh x): the
#:                    rounding of the correction is damped by |x s P| <= 0.154|x|;
#:   a >= 16:         +-1 (+-Inf included); NaN: x.
#: Only + - * / and compares in float (no libm call apart from the inline fabsf),
#: integer adds and compares on the bit pattern; -std=c99 does not contract, so
#: the host and the Cortex-M4F round every operation identically and one
#: exhaustive host run measures both.
TANHF_C = """\
/* Float32 tanh of the kernel (codegen/cgen_f32.py TANHF_C): max error 1.07 ulp
 * (1.67 u = 2^-24 relative) against the exact tanh over every float32, measured
 * exhaustively (tests/test_codegen.py); odd, monotone, |result| <= 1; NaN -> NaN,
 * +-0 -> +-0, +-Inf -> +-1. The bit-pattern tests need a 32-bit unsigned int. */
typedef char piezo_ctrl_tanhf_needs_32bit_unsigned[(sizeof(unsigned int) == sizeof(float)) ? 1 : -1];
static float piezo_ctrl_tanhf(float x)
{
    union { float f; unsigned int u; } e;
    float a = fabsf(x), s, p, t;
    int k;
    e.f = a;
    if (e.u - 0x3f400000u < 0x02400000u) { /* 0.75 <= |x| < 16 */
        t = a * 2.8853900817779268f; /* 2/ln 2 */
        k = (int)(t + 0.5f);         /* 2..46 */
        t = (float)k;
        s = (a + a) - t * 0.693145751953125f; /* ln 2 high part, exact product */
        s = s - t * 1.428606765330187e-06f;   /* ln 2 low part */
        p = 0.0013814615085721016f;
        p = p * s + 0.008368711918592453f;
        p = p * s + 0.04166838899254799f;
        p = p * s + 0.1666652113199234f;
        p = p * s + 0.4999999403953552f;
        e.f = (s + (s * s) * p) + 1.0f; /* e^r */
        e.u += (unsigned int)k << 23;   /* e^2a = 2^k e^r, exact */
        t = 2.0f / (e.f + 1.0f);
        return x < 0.0f ? t - 1.0f : 1.0f - t;
    }
    if (e.u < 0x3f400000u) {                  /* |x| < 0.75 */
        if (e.u <= 0x39800000u) return x;     /* |x| <= 2^-12, +-0 */
        s = x * x;
        p = 0.0017369354609400034f;
        p = p * s + -0.007657255046069622f;
        p = p * s + 0.021452033892273903f;
        p = p * s + -0.053892724215984344f;
        p = p * s + 0.1333269476890564f;
        p = p * s + -0.33333316445350647f;
        return x + x * (s * p);
    }
    if (e.u > 0x7f800000u) return x;          /* NaN */
    return x < 0.0f ? -1.0f : 1.0f;           /* |x| >= 16, +-Inf */
}
"""

#: Name of the generated float32 expm1 (a static function of piezo_ctrl_f32.c, emitted when
#: the kernel has an expm1: the sampled formulation's phi_1 of the state).
EXPM1F_NAME = "piezo_ctrl_expm1f"

#: The float32 expm1 of the f32 controller kernel (newlib's expm1f: 624 B of flash and
#: about 150 cycles on the Cortex-M4F). Monotone; NaN -> NaN, +-0 and |x| < 2^-25 -> x
#: (expm1 x = x(1 + x/2 + ...), relative error < 2^-26), x <= -17.32868 (where
#: e^x <= 2^-25 and the result rounds to -1) -> -1, x >= 88.7228394 -> +Inf. Otherwise
#: e^x - 1 = 2^k (e^r - 1) + (2^k - 1), k = round-ish(x/ln 2) (the rounding point at
#: 0.64 for x > 0: r in [-ln2/2, 0.64 ln2], so that k = 1 never meets the cancellation
#: of 2 p + 1 with p near -0.29), r = x - k ln2_hi - k ln2_lo + c (Cody-Waite; ln2_hi
#: has 15 bits so k*ln2_hi is exact; c, the rounding of the subtraction of the low part,
#: recovered exactly, enters at first order), e^r - 1 = r + r^2 Q(r), Q of degree 5
#: (minimax of (e^r - 1 - r)/r^2 on the reduced interval, relative to e^r - 1). For
#: -24 <= k <= 24, 2^k p and 2^k - 1 are exact and one rounding forms the sum; beyond,
#: ((p + 1) 2) 2^(k-1) (the -1 is below half an ulp: k <= 128 without overflow of 2^k)
#: and (p + 1) 2^k - 1 (k = -25). Only + - * and compares in float, integer operations
#: on the bit pattern, no libm call: host and Cortex-M4F round identically (-std=c99,
#: no contraction), so one exhaustive host run measures both.
EXPM1F_C = """\
/* Float32 expm1 of the kernel (codegen/cgen_f32.py EXPM1F_C): max error 1.19 ulp
 * (1.63 u = 2^-24 relative) against the exact expm1 over every float32, measured exhaustively
 * (tests/test_expm1f.py); monotone; NaN -> NaN, +-0 -> +-0, -Inf -> -1, +Inf -> +Inf. */
typedef char piezo_ctrl_expm1f_needs_32bit_unsigned[(sizeof(unsigned int) == sizeof(float)) ? 1 : -1];
static float piezo_ctrl_expm1f(float x)
{
    union { float f; unsigned int u; } e;
    float t, h, c, r, s, p;
    int k;
    e.f = x;
    if ((e.u & 0x7fffffffu) - 0x33000000u < 0x0fb17218u) { /* 2^-25 <= |x| < 88.7228394 */
        if (e.u >= 0xc18aa123u) return -1.0f;            /* x <= -17.3286800 (-Inf included) */
        t = x * 1.4426950216293335f;                     /* 1/ln 2 */
        k = (int)(x < 0.0f ? t - 0.5f : t + 0.36f);      /* -25..128, r in [-ln2/2, 0.64 ln2] */
        t = (float)k;
        h = x - t * 0.693145751953125f;                  /* ln 2 high part: exact */
        c = t * 1.428606765330187e-06f;                  /* ln 2 low part */
        r = h - c;
        c = (h - r) - c;                                 /* the rounding of r, exactly */
        s = r * r;
        p = 0.00020668533397838473f;
        p = p * r + 0.0013945719692856073f;
        p = p * r + 0.00833198893815279f;
        p = p * r + 0.04166628047823906f;
        p = p * r + 0.16666671633720398f;
        p = p * r + 0.5f;
        p = r + (s * p + c);                             /* e^(r+c) - 1, |r| <= ln2/2 */
        if (k > 24) {                                    /* 1 is below half an ulp */
            e.u = (unsigned int)(k + 126) << 23;         /* 2^(k-1) */
            return ((p + 1.0f) * 2.0f) * e.f;
        }
        if (k < -24) {
            e.u = (unsigned int)(k + 127) << 23;
            return (p + 1.0f) * e.f - 1.0f;
        }
        e.u = (unsigned int)(k + 127) << 23;             /* 2^k */
        return e.f * p + (e.f - 1.0f);                   /* 2^k p exact, 2^k - 1 exact */
    }
    if ((e.u & 0x7fffffffu) < 0x33000000u || (e.u & 0x7fffffffu) > 0x7f800000u)
        return x;                                        /* |x| < 2^-25, +-0, NaN */
    return x < 0.0f ? -1.0f : x * 1.70141183e38f;       /* x <= -88.7: -1; x >= 88.7: +Inf */
}
"""

#: Generated float32 functions of the f32 controller kernel, by CasADi operation: the
#: tape emitter calls these instead of libm (codegen/tape.py ``calls``).
GENERATED = {ca.OP_TANH: TANHF_NAME, ca.OP_EXPM1: EXPM1F_NAME}


class CodegenError(RuntimeError):
    """The CasADi output did not have the expected shape."""


def _chunks(src: str) -> list[str]:
    """Top-level pieces of a CasADi dump (CasADi separates them by blank lines)."""
    return [c for c in src.split("\n\n") if c.strip()]


def _keep(chunk: str, name: str) -> bool:
    """Keep helpers, the kernel, <fn> entry, work sizes and the size probes; drop the rest."""
    body = chunk.lstrip()
    if body.startswith("/* This file was automatically generated"):
        return False  # our own stamp replaces it
    if body.startswith("#ifdef __cplusplus") or body.startswith("#ifndef casadi_real") \
            or body.startswith("#ifndef casadi_int") or body.startswith("/* Symbol visibility"):
        return False  # the wrapper defines casadi_real/int and the guards
    if re.search(r"static const casadi_int casadi_s\d+\[", body):
        return False  # sparsity patterns: only used by the dropped query functions
    drops = ("_checkout(", "_release(", "_incref(", "_decref(", "_n_in(", "_n_out(", "_default_in(",
             "_name_in(", "_name_out(", "_sparsity_in(", "_sparsity_out(", "_work_bytes(")
    if any(f"{name}{d}" in body for d in drops):
        return False
    if "} /* extern \"C\" */" in body:
        return False
    return True


def _strip_config_block(chunk: str, name: str) -> str:
    """The config chunk holds casadi_version + size probes; keep only the size probes."""
    if f"{name}_casadi_version(" not in chunk:
        return chunk
    lines = [ln for ln in chunk.splitlines() if "_casadi_int_size" in ln or "_casadi_real_size" in ln]
    if len(lines) != 2:
        raise CodegenError("CasADi size probes not found")
    return "/* ABI probes: the host loader refuses a library whose real/int size differ */\n" + "\n".join(lines)


def _static_helpers(chunk: str) -> str:
    # "casadi_real casadi_fmax(casadi_real x, ...) {" -> static, and C99-only body
    chunk = re.sub(r"^casadi_real (casadi_\w+)\(", r"static casadi_real \1(", chunk, flags=re.M)
    # drop the pre-C99 fallback branches: this code is C99 by contract
    return re.sub(r"/\* Pre-c99 compatibility \*/\n#if __STDC_VERSION__ < 199901L\n.*?\n#else\n(.*?)\n#endif",
                  r"\1", chunk, flags=re.S)


def _void_unused(chunk: str) -> str:
    """casadi_f0(arg, res, iw, w, mem): iw, w, mem unused when the tape uses locals."""
    m = re.match(r"(/\*.*?\*/\n)?(static int casadi_f\d+\(.*?\) \{\n)", chunk, flags=re.S)
    if not m:
        if re.search(r"CASADI_SYMBOL_EXPORT int \w+\(const casadi_real\*\* arg.*?\)\{", chunk):
            return chunk  # the exported entry forwards every argument
        return chunk
    body = chunk[m.end():]
    uses = [v for v in ("iw", "w", "mem") if not re.search(rf"(?<![\w\[]){v}(?![\w\]])", body)]
    voids = "".join(f"  (void){v};\n" for v in uses)
    return chunk[:m.end()] + voids + body


def postprocess(src: str, name: str, real: str) -> str:
    """Firmware kernel C from a CasADi ``CodeGenerator.dump()`` of function *name*."""
    out = []
    for chunk in _chunks(src):
        if not _keep(chunk, name):
            continue
        chunk = _strip_config_block(chunk, name)
        chunk = _static_helpers(chunk)
        chunk = _void_unused(chunk)
        chunk = _NULL_READ.sub(r"arg[\1][\2]", chunk)
        chunk = _NULL_WRITE.sub("", chunk)
        chunk = _LOGIC.sub(r"(!(\1>=0 && \1<=0) \2 !(\3>=0 && \3<=0))", chunk)
        chunk = _TRUTH.sub(r"(!(\1>=0 && \1<=0)?", chunk)
        chunk = _NOT.sub(r"(\1>=0 && \1<=0)", chunk)
        out.append(chunk)
    out = _drop_unused_helpers(out)
    text = "\n\n".join(out) + "\n"
    if real == "float":
        text = to_float32(text)
        audit_float32(text)
    return text


#: the macro a host build defines (codegen/host.py HOST_ABI) to get the host-only entry points
HOST_ABI = "PIEZO_CTRL_HOST_ABI"
_PROBES = re.compile(r"/\* ABI probes:[^\n]*\*/\n(?:CASADI_SYMBOL_EXPORT int \w+_casadi_(?:int|real)_size\(void\)[^\n]*\n){2}")


def host_abi_only(text: str, name: str) -> str:
    """``<name>_work`` and the size probes under ``#if defined(PIEZO_CTRL_HOST_ABI)``: only the
    host loader (codegen/loader.py) calls them, the firmware API reads the work sizes as
    constants, so a firmware object carries none of them (64 B at -O2 per kernel)."""
    work = re.compile(rf"CASADI_SYMBOL_EXPORT int {name}_work\(.*?\n\}}\n", flags=re.S)
    for pat in (_PROBES, work):
        found = pat.findall(text)
        if len(found) != 1:
            raise CodegenError(f"{name}: {len(found)} host-only blocks where one was expected")
        text = text.replace(found[0], f"#if defined({HOST_ABI}) /* host builds only (codegen/host.py) */\n"
                            f"{found[0]}#endif\n")
    return text


def _drop_unused_helpers(chunks: list[str]) -> list[str]:
    """Remove CasADi's static helpers (and their prefix #defines) that no other chunk
    calls: the tape emitter writes fmin/fmax inline, which leaves casadi_fmin/fmax
    unused (-Wunused-function)."""
    helper = re.compile(r"static casadi_real (casadi_\w+)\(")
    while True:
        unused = {}
        for i, c in enumerate(chunks):
            m = helper.match(c.lstrip())
            if m and not any(re.search(rf"(?<!\w){m.group(1)}\(", o) for j, o in enumerate(chunks) if j != i):
                unused[i] = m.group(1)
        if not unused:
            return chunks
        names = set(unused.values())
        chunks = ["\n".join(ln for ln in c.splitlines()
                            if not any(re.fullmatch(rf"#define {n} CASADI_PREFIX\(\w+\)", ln.strip()) for n in names))
                  for i, c in enumerate(chunks) if i not in unused]


def _code_only(text: str) -> str:
    """Text with comments and preprocessor lines removed (what the compiler reads as code)."""
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    return "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("#"))


def to_float32(text: str) -> str:
    """Suffix every floating literal with f and map libm calls to their float variants."""
    def lit(m):
        return m.group(1) + "f"

    def call(m):
        fn = m.group(1)
        return LIBM_F32.get(fn, fn) + "("

    parts = re.split(r"(/\*.*?\*/)", text, flags=re.S)  # leave comments alone
    for i in range(0, len(parts), 2):
        lines = parts[i].split("\n")
        for j, ln in enumerate(lines):
            if ln.lstrip().startswith("#"):
                continue
            ln = _FLOAT_LIT.sub(lit, ln)
            lines[j] = _CALL.sub(call, ln)
        parts[i] = "\n".join(lines)
    return "".join(parts)


def audit_float32(text: str) -> None:
    """Raise CodegenError if a double literal or a double libm call survived."""
    code = _code_only(text)
    bad_lit = [m.group(0) for m in _FLOAT_LIT.finditer(code)
               if not code[m.end():m.end() + 1] == "f"]
    if bad_lit:
        raise CodegenError(f"double literals left in float kernel: {bad_lit[:5]}")
    bad_call = sorted({m.group(1) for m in _CALL.finditer(code) if m.group(1) in LIBM_F32})
    if bad_call:
        raise CodegenError(f"double libm calls left in float kernel: {bad_call}")
    known = set(LIBM_F32.values()) | {"sizeof", "if", "return", "switch", "for", "while",
                                     "isfinite"}  # isfinite: type-generic macro, no promotion
    calls = {m.group(1) for m in _CALL.finditer(code)}
    unknown = sorted(c for c in calls if c not in known and not c.startswith("casadi_")
                     and not c.startswith("piezo_") and c not in ("int",))
    if unknown:
        raise CodegenError(f"unexpected calls in float kernel (map them in LIBM_F32): {unknown}")


def work_sizes(src: str, name: str) -> dict:
    """sz_arg, sz_res, sz_iw, sz_w as printed in the dump's ``<name>_work`` function."""
    m = re.search(rf"int {name}_work\(.*?\{{(.*?)return 0;", src, flags=re.S)
    if not m:
        raise CodegenError(f"{name}_work not found in CasADi output")
    sizes = dict(re.findall(r"if \((sz_\w+)\) \*\1 = (\d+);", m.group(1)))
    if set(sizes) != {"sz_arg", "sz_res", "sz_iw", "sz_w"}:
        raise CodegenError(f"{name}_work: unexpected body {m.group(1)!r}")
    return {k: int(v) for k, v in sizes.items()}


def libm_calls(text: str) -> list[str]:
    """libm functions the (post-processed) code calls, sorted."""
    allm = set(LIBM_F32) | set(LIBM_F32.values())
    return sorted({m.group(1) for m in _CALL.finditer(_code_only(text)) if m.group(1) in allm})
