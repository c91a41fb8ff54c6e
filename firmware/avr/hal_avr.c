/* ATmega2560 implementation of core/omni_hal.h (pin map in pins.h). */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>

#include "../core/omni_hal.h"
#include "../core/omni_proto.h"
#include "hal_avr.h"
#include "pins.h"

#ifndef OMNI_BAUD
#define OMNI_BAUD 115200UL
#endif
#define RX_SIZE 128u /* powers of two: the index wraps with a mask */
#define TX_SIZE 256u

static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail;
static volatile uint8_t tx_buf[TX_SIZE];
static volatile uint8_t tx_head, tx_tail; /* TX_SIZE 256: uint8_t wraps by itself */
static volatile uint32_t us_base;         /* us at the last timer-5 compare match */
static volatile uint8_t tick;
static volatile int32_t enc[OMNI_MOTORS];

ISR(USART0_RX_vect) {
    static uint8_t in_body; /* the last byte was not a delimiter */
    uint8_t b = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1u) & (RX_SIZE - 1u));
    if (b == 0 && in_body)
        PROBE_PORT |= (uint8_t)(1u << PROBE_BIT); /* a frame ended: the latency probe starts */
    in_body = b != 0;
    if (next != rx_tail) { /* full: the byte is lost, as on an overrun; the CRC catches it */
        rx_buf[rx_head] = b;
        rx_head = next;
    }
}

ISR(USART0_UDRE_vect) {
    if (tx_head == tx_tail) {
        UCSR0B &= (uint8_t)~(1u << UDRIE0);
        return;
    }
    UDR0 = tx_buf[tx_tail];
    tx_tail++;
}

ISR(TIMER5_COMPA_vect) {
    us_base += 1000u;
    tick = 1;
}

/* 2x quadrature: A changed; A != B counts forward. Pins are read first thing. */
#define ENC_ISR(vect, i, pinreg, abit)                                           \
    ISR(vect) {                                                                  \
        uint8_t a = (uint8_t)((pinreg >> (abit)) & 1u);                          \
        uint8_t b = (uint8_t)((ENC_B_PIN >> (ENC_B_SHIFT + (i))) & 1u);          \
        if (a ^ b)                                                               \
            enc[i]++;                                                            \
        else                                                                     \
            enc[i]--;                                                            \
    }
ENC_ISR(INT4_vect, 0, PINE, 4)
ENC_ISR(INT5_vect, 1, PINE, 5)
ENC_ISR(INT3_vect, 2, PIND, 3)
ENC_ISR(INT2_vect, 3, PIND, 2)

void hal_init(void) {
    /* UART0, 8N1, double speed: UBRR = F_CPU / (8 * baud) - 1 (1 at 1 Mbaud: exact). */
    UCSR0A = (uint8_t)(1u << U2X0);
    UBRR0 = (uint16_t)(F_CPU / (8UL * OMNI_BAUD) - 1UL);
    UCSR0C = (uint8_t)((1u << UCSZ01) | (1u << UCSZ00));
    UCSR0B = (uint8_t)((1u << RXEN0) | (1u << TXEN0) | (1u << RXCIE0));
    /* PWM: timers 1 and 4, fast PWM mode 14 (WGM 1110), TOP = ICR, clk/1. Outputs off. */
    TCCR1A = (uint8_t)(1u << WGM11);
    TCCR1B = (uint8_t)((1u << WGM13) | (1u << WGM12) | (1u << CS10));
    ICR1 = PWM_TOP;
    TCCR4A = (uint8_t)(1u << WGM41);
    TCCR4B = (uint8_t)((1u << WGM43) | (1u << WGM42) | (1u << CS40));
    ICR4 = PWM_TOP;
    DDRB |= (uint8_t)((1u << PB5) | (1u << PB6));
    DDRH |= (uint8_t)((1u << PH3) | (1u << PH4));
    DIR_DDR |= DIR_MASK;
    PROBE_DDR |= (uint8_t)(1u << PROBE_BIT);
    /* Fault inputs with pull-ups: an unconnected input reads "no fault". */
    FAULT_PORT |= (uint8_t)((1u << FAULT_OVERCURRENT_BIT) | (1u << FAULT_UNDERVOLTAGE_BIT));
    /* Encoders: INT2..INT5 on any edge (ISCn1:0 = 01). */
    EICRA = (uint8_t)((1u << ISC20) | (1u << ISC30));
    EICRB = (uint8_t)((1u << ISC40) | (1u << ISC50));
    EIMSK = (uint8_t)((1u << INT2) | (1u << INT3) | (1u << INT4) | (1u << INT5));
    /* Clock: timer 5 CTC (WGM 0100), clk/8 = 0.5 us per tick, compare every 1 ms. */
    TCCR5A = 0;
    TCCR5B = (uint8_t)((1u << WGM52) | (1u << CS51));
    OCR5A = 1999u;
    TIMSK5 = (uint8_t)(1u << OCIE5A);
}

uint8_t hal_uart_read(uint8_t *b) {
    if (rx_head == rx_tail)
        return 0;
    *b = rx_buf[rx_tail];
    rx_tail = (uint8_t)((rx_tail + 1u) & (RX_SIZE - 1u));
    return 1;
}

uint16_t hal_uart_tx_room(void) {
    return (uint16_t)(TX_SIZE - 1u - (uint8_t)(tx_head - tx_tail));
}

uint8_t hal_uart_write(const uint8_t *data, uint8_t n) {
    if (hal_uart_tx_room() < n)
        return 0;
    for (uint8_t i = 0; i < n; i++) {
        tx_buf[tx_head] = data[i];
        tx_head++;
    }
    UCSR0B |= (uint8_t)(1u << UDRIE0);
    return 1;
}

uint8_t hal_uart_rx_pending(void) { return rx_head != rx_tail; }
uint8_t hal_tick_pending(void) { return tick; }

uint8_t hal_tick_taken(void) {
    uint8_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        t = tick;
        tick = 0;
    }
    return t;
}

uint32_t hal_micros(void) {
    uint32_t base;
    uint16_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        base = us_base;
        t = TCNT5;
        if ((TIFR5 & (1u << OCF5A)) && t < 1000u)
            base += 1000u; /* the compare matched but its interrupt has not run yet */
    }
    return base + (uint32_t)(t >> 1);
}

void hal_apply_duty(const int16_t *duty, uint8_t n) {
    static volatile uint16_t *const ocr[OMNI_MOTORS] = {&OCR1A, &OCR1B, &OCR4A, &OCR4B};
    static const uint8_t com[OMNI_MOTORS] = {1u << COM1A1, 1u << COM1B1, 1u << COM4A1, 1u << COM4B1};
    uint16_t val[OMNI_MOTORS];
    uint8_t on1 = 0, on4 = 0, dir = 0;
    for (uint8_t i = 0; i < OMNI_MOTORS && i < n; i++) {
        uint16_t mag = (uint16_t)(duty[i] < 0 ? -duty[i] : duty[i]);
        /* Nearest of the 800 steps: counts * 800 / 32768, rounded (a shift, not a 32-bit
         * division: 4 of those were half the receive-to-apply time); 32767 gives 800. */
        uint16_t steps = (uint16_t)(((uint32_t)mag * (PWM_TOP + 1u) + 16384UL) >> 15);
        val[i] = steps ? (uint16_t)(steps - 1u) : 0u;
        if (steps) { /* duty 0 leaves the pin disconnected from the timer, PORT = 0: off */
            if (i < 2)
                on1 |= com[i];
            else
                on4 |= com[i];
        }
        if (duty[i] < 0)
            dir |= (uint8_t)(1u << i);
    }
    const uint8_t com1 = (uint8_t)(com[0] | com[1]), com4 = (uint8_t)(com[2] | com[3]);
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        for (uint8_t i = 0; i < OMNI_MOTORS && i < n; i++)
            *ocr[i] = val[i];
        TCCR1A = (uint8_t)((TCCR1A & (uint8_t)~com1) | on1);
        TCCR4A = (uint8_t)((TCCR4A & (uint8_t)~com4) | on4);
        DIR_PORT = (uint8_t)((DIR_PORT & (uint8_t)~DIR_MASK) | dir);
    }
}

int32_t hal_encoder(uint8_t motor) {
    int32_t v;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { v = enc[motor]; }
    return v;
}

uint16_t hal_fault_inputs(void) {
    uint8_t pins = FAULT_PIN;
    uint16_t f = 0;
    if (!(pins & (1u << FAULT_OVERCURRENT_BIT)))
        f |= OMNI_FAULT_OVERCURRENT;
    if (!(pins & (1u << FAULT_UNDERVOLTAGE_BIT)))
        f |= OMNI_FAULT_UNDERVOLTAGE;
    return f;
}
