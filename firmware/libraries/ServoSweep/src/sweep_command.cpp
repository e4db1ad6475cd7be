#include "sweep_command.h"

#include <math.h>
#include <string.h>

// Message text lives in flash on the AVR (the Uno has 2 KB of RAM); on the host it is ordinary memory.
#ifdef __AVR__
#include <avr/pgmspace.h>
#define SW_STR(s) PSTR(s)
#define SW_READ(p) ((char)pgm_read_byte(p))
#else
#define SW_STR(s) (s)
#define SW_READ(p) (*(p))
#endif

namespace sweep {

namespace {

// Bounded message builder: never overruns, always terminated.
struct Msg {
  char* buf;
  uint8_t cap, len;
  Msg(char* b, uint8_t c) : buf(b), cap(c), len(0) {
    if (cap) buf[0] = 0;
  }
  void ch(char c) {
    if (len + 1 < cap) {
      buf[len++] = c;
      buf[len] = 0;
    }
  }
  void str_P(const char* s) {  // s in flash on the AVR
    for (char c; (c = SW_READ(s)) != 0; ++s) ch(c);
  }
  void str(const char* s, uint8_t n) {
    for (uint8_t i = 0; i < n && s[i]; ++i) ch(s[i]);
  }
  void num(float v) {  // one decimal; avoids printf's float support, which the AVR lacks by default
    if (v != v) {
      str_P(SW_STR("nan"));
      return;
    }
    if (v < 0) {
      ch('-');
      v = -v;
    }
    if (v > 1e9f) v = 1e9f;
    uint32_t tenths = (uint32_t)(v * 10.0f + 0.5f);
    char digits[12];
    uint8_t n = 0;
    uint32_t whole = tenths / 10;
    do {
      digits[n++] = (char)('0' + whole % 10);
      whole /= 10;
    } while (whole);
    while (n) ch(digits[--n]);
    ch('.');
    ch((char)('0' + tenths % 10));
  }
};

enum Key { K_MIN, K_MAX, K_SPEED, K_ACCEL, K_RATE, K_CENTER, K_USPD, K_COUNT };

const char* key_name(uint8_t k) {
  switch (k) {
    case K_MIN: return SW_STR("min_deg");
    case K_MAX: return SW_STR("max_deg");
    case K_SPEED: return SW_STR("speed_dps");
    case K_ACCEL: return SW_STR("accel_dps2");
    case K_RATE: return SW_STR("rate_hz");
    case K_CENTER: return SW_STR("center_us");
    default: return SW_STR("us_per_deg");
  }
}

float* field(SweepParams* p, uint8_t k) {
  switch (k) {
    case K_MIN: return &p->min_deg;
    case K_MAX: return &p->max_deg;
    case K_SPEED: return &p->speed_dps;
    case K_ACCEL: return &p->accel_dps2;
    case K_RATE: return &p->rate_hz;
    case K_CENTER: return &p->center_us;
    default: return &p->us_per_deg;
  }
}

bool key_equals(uint8_t k, const char* s, uint8_t n) {
  const char* name = key_name(k);
  for (uint8_t i = 0; i < n; ++i, ++name) {
    if (SW_READ(name) != s[i]) return false;
  }
  return SW_READ(name) == 0;
}

bool is_sep(char c) { return c == ' ' || c == ',' || c == '\t' || c == '\r' || c == '\n'; }

int8_t reject(Msg& m, const char* why_P, uint8_t key) {
  m.len = 0;
  m.buf[0] = 0;
  m.str_P(SW_STR("rejected: "));
  if (key < K_COUNT) {
    m.str_P(key_name(key));
    m.ch(' ');
  }
  m.str_P(why_P);
  return CMD_REJECTED;
}

}  // namespace

bool parse_decimal(const char* s, const char* end, float* out) {
  bool neg = false;
  if (s < end && (*s == '-' || *s == '+')) neg = (*s++ == '-');
  float v = 0, scale = 1;
  bool digits = false, point = false;
  for (; s < end; ++s) {
    if (*s >= '0' && *s <= '9') {
      digits = true;
      if (point) {
        scale *= 0.1f;
        v += (*s - '0') * scale;
      } else {
        v = v * 10.0f + (*s - '0');
        if (v > 1e9f) return false;
      }
    } else if (*s == '.' && !point) {
      point = true;
    } else {
      return false;
    }
  }
  if (!digits) return false;
  *out = neg ? -v : v;
  return true;
}

int8_t validate_params(SweepParams* p, char* buf, uint8_t cap) {
  Msg m(buf, cap);
  for (uint8_t k = 0; k < K_COUNT; ++k) {
    float v = *field(p, k);
    if (!(v == v) || v > 1e9f || v < -1e9f) return reject(m, SW_STR("is not a number"), k);
  }
  if (!(p->speed_dps > 0 && p->speed_dps <= SPEED_MAX_DPS)) return reject(m, SW_STR("must be in (0, 1000]"), K_SPEED);
  if (!(p->accel_dps2 > 0 && p->accel_dps2 <= ACCEL_MAX_DPS2))
    return reject(m, SW_STR("must be in (0, 20000]"), K_ACCEL);
  if (!(p->rate_hz >= RATE_MIN_HZ && p->rate_hz <= RATE_MAX_HZ)) return reject(m, SW_STR("must be in [50, 300]"), K_RATE);
  if (!(p->center_us >= SERVO_PULSE_MIN_US && p->center_us <= SERVO_PULSE_MAX_US))
    return reject(m, SW_STR("must lie inside the servo's pulse range"), K_CENTER);
  float mag = p->us_per_deg < 0 ? -p->us_per_deg : p->us_per_deg;
  if (!(mag >= US_PER_DEG_MIN && mag <= US_PER_DEG_MAX)) return reject(m, SW_STR("must be in [1, 50] by magnitude"), K_USPD);
  if (!(p->max_deg - p->min_deg >= SPAN_MIN_DEG)) return reject(m, SW_STR("must exceed min_deg by 1 or more"), K_MAX);
  float lo, hi;
  servo_angle_range(*p, &lo, &hi);
  int8_t result = CMD_OK;
  if (p->min_deg < lo || p->min_deg > hi || p->max_deg < lo || p->max_deg > hi) {
    result = CMD_CLAMPED;
    if (p->min_deg < lo) p->min_deg = lo;
    if (p->min_deg > hi) p->min_deg = hi;
    if (p->max_deg < lo) p->max_deg = lo;
    if (p->max_deg > hi) p->max_deg = hi;
    if (!(p->max_deg - p->min_deg >= SPAN_MIN_DEG))
      return reject(m, SW_STR("leaves less than 1 deg inside the servo's range"), K_MAX);
  }
  if (result == CMD_CLAMPED) m.str_P(SW_STR("clamped to the servo range: "));
  else m.str_P(SW_STR("ok: "));
  format_params(*p, m.buf + m.len, (uint8_t)(m.cap - m.len));
  return result;
}

int8_t apply_command(const char* text, SweepParams* current, char* buf, uint8_t cap) {
  SweepParams p = *current;
  Msg m(buf, cap);
  bool any = false;
  const char* s = text;
  for (;;) {
    while (*s && is_sep(*s)) ++s;
    if (!*s) break;
    const char* tok = s;
    while (*s && !is_sep(*s)) ++s;
    const char* eq = tok;
    while (eq < s && *eq != '=') ++eq;
    if (eq == s) return reject(m, SW_STR("expected key=value"), K_COUNT);
    uint8_t k = 0;
    while (k < K_COUNT && !key_equals(k, tok, (uint8_t)(eq - tok))) ++k;
    if (k == K_COUNT) {
      m.str_P(SW_STR("rejected: unknown key "));
      m.str(tok, (uint8_t)(eq - tok));
      return CMD_REJECTED;
    }
    if (!parse_decimal(eq + 1, s, field(&p, k))) return reject(m, SW_STR("needs a plain decimal number"), k);
    any = true;
  }
  if (!any) return reject(m, SW_STR("empty command"), K_COUNT);
  int8_t result = validate_params(&p, buf, cap);
  if (result != CMD_REJECTED) *current = p;
  return result;
}

void format_params(const SweepParams& p, char* buf, uint8_t cap) {
  Msg m(buf, cap);
  SweepParams copy = p;
  for (uint8_t k = 0; k < K_COUNT; ++k) {
    if (k) m.ch(' ');
    m.str_P(key_name(k));
    m.ch('=');
    m.num(*field(&copy, k));
  }
}

}  // namespace sweep
